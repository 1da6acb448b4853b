"""``pijepa plan`` / ``pijepa evaluate`` / ``plan_cast.py``: arguments checked before any work."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pijepa_trl.cli import main
from pijepa_trl.configuration import ReuseRefused, write_config
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.encoders.cache import FeatureCache
from pijepa_trl.encoders.learned_encoder import SHIPPED_WEIGHTS
from pijepa_trl.evaluation.config import PlanCastConfig
from pijepa_trl.evaluation.stages import training_done

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--windows", "0"], "windows: expected >= 1, found 0"),
        (["--seeds", "0", "0"], "seeds: expected distinct values, found [0, 0]"),
        (["--seeds", "0", "70000"], "seeds: expected integers in [0, 2**16), found 70000"),
        (["--closed-loop-methods", "Octo", "Octo"], "closed_loop_methods: expected distinct"),
        (["--encoder", "nope"], "encoder: expected one of navworld, dinov2, vjepa2"),
        (["--data", "/no/such/folder"], "data: expected an existing folder"),
        (["--format", "navworld", "--data", "/"], "format='navworld' generates its episodes"),
        (["--image-size", "0"], "image_size: expected none or >= 1, found 0"),
        (["--threads", "100000"], "threads: expected none or 1 to"),
        # windows longer than the episodes NavWorld will generate: known before generating
        (
            ["--world-model.loss.rollout-steps", "30"],
            "the world model's training reads windows of 33 frames (context 3 + 30 steps), "
            "found generated NavWorld episodes of 20 frames",
        ),
        (["--world-model.eval.horizon", "18"], "the world model's validation reads windows of 21"),
        (["--policy.horizon", "20"], "the policy's training reads windows of 21 frames"),
        (["--image-size", "-3"], "image_size: expected none or >= 1, found -3"),
        (["--windows", "abc"], "expected int, found 'abc'"),
        (["--navworld.fov-deg", "200"], "fov_deg: expected in [20, 170] degrees, found 200.0"),
        (["--navworld.supersample", "0"], "supersample"),
        # Default MPPI overrides num_samples: PiJEPA's own bad value is still caught
        (
            ["--mppi", '{"num_samples": -1}'],
            "PiJEPA's open loop (mppi): num_samples: expected a positive int, found -1",
        ),
        (
            ["--closed-loop-mppi", '{"num_elites": 64}'],
            "PiJEPA's closed loop (mppi, closed_loop_mppi): num_elites: expected 1 <= num_elites",
        ),
        (
            ["--default-mppi", '{"num_elites": 500}'],
            "Default MPPI's open loop (mppi, default_mppi): num_elites",
        ),
        (["--encoder", "dinov2"], "weights: encoder 'dinov2_vits14' needs weights"),
        (["--policy-encoder", "vjepa2"], "policy_weights: encoder 'vjepa2_vitl' needs weights"),
        (["--weights", "/no/such/weights.pt"], "weights: expected an existing weights file"),
        # the weights files themselves, before a dataset is generated or imported for them
        (
            ["--weights", str(Path(__file__))],
            "weights: " + str(Path(__file__)) + ": expected a learned-encoder checkpoint "
            "(pijepa train-encoder), found a file that does not load (UnpicklingError: not a "
            "PyTorch file",
        ),
        (["--encoder", "navworld", "--weights", str(SHIPPED_WEIGHTS)], "takes no weights"),
        (
            ["--encoder", "dinov2", "--weights", str(SHIPPED_WEIGHTS)],
            "(as dinov2_vits14): the checkpoint does not fit the architecture; missing keys",
        ),
        (
            ["--policy-encoder", "vjepa2", "--policy-weights", str(SHIPPED_WEIGHTS)],
            "policy_weights: " + str(SHIPPED_WEIGHTS) + ": expected a checkpoint with "
            "top-level key 'encoder'",
        ),
    ],
)
def test_plan_rejects_bad_arguments_before_any_work(tmp_path, capsys, flags, expected):
    out = tmp_path / "run"
    try:
        code = main(["plan", "--out", str(out), *flags])
    except SystemExit as e:  # a flag argparse itself cannot convert
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    assert "error:" in err and expected in err and "Traceback" not in err
    assert not (out / "data").exists()  # nothing was done


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_and_unwritable_out_say_so_in_one_line(tmp_path, capsys):
    assert main(["plan", "--out", str(tmp_path / "r"), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no CUDA device" in err[0]
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["plan", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out: expected a writable folder" in err[0]


def fake_checkpoints(folder, **state) -> dict[str, str]:
    """A world-model and a policy checkpoint holding ``state`` (no weights):
    ``{kind: its folder}``, for the checks that read no tensors."""
    from pijepa_trl.training.checkpoint import save_checkpoint

    out = {}
    for kind in ("world_model", "policy"):
        (folder / kind).mkdir()
        save_checkpoint(folder / kind / "checkpoint.pt", {"kind": kind, **state})
        out[kind] = str(folder / kind)
    return out


def test_evaluate_checks_its_paths(tmp_path, capsys):
    assert main(["evaluate", "--out", str(tmp_path / "e")]) == 2
    assert "world_model: expected a path" in capsys.readouterr().err
    # --data a folder that is no store (a feature cache, say): once exit 1 and a run.log
    models = fake_checkpoints(tmp_path, model_config={"window": 3})
    args = ["evaluate", "--world-model", models["world_model"], "--policy", models["policy"]]
    assert main([*args, "--data", str(tmp_path), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path}: not an episode store (no store.json)" in err[0], err
    assert not (tmp_path / "e").exists()


def test_evaluate_checks_the_recorded_encoders_before_any_work(tiny_store, tmp_path, capsys):
    """Where evaluate encodes the frames itself (no --features), the encoder each checkpoint
    recorded must still load: weights moved away, or the shipped ones replaced since the
    training, are one line and exit 2 before a model is loaded or a frame encoded."""
    for k, (spec, expected) in enumerate(
        (
            (
                {"name": "dinov2_vits14", "weights": "/moved/dinov2.pth", "options": {}},
                "world_model's encoder: expected an existing weights file or folder, found "
                "'/moved/dinov2.pth'",
            ),
            (
                {"name": "navworld_learned", "options": {"weights_sha256": "0" * 64}},
                "world_model's encoder: encoder 'navworld_learned':",
            ),
        )
    ):
        folder = tmp_path / f"c{k}"
        folder.mkdir()
        models = fake_checkpoints(folder, extras={"image_encoder": spec})
        out = tmp_path / f"e{k}"
        args = ["evaluate", "--world-model", models["world_model"], "--policy", models["policy"]]
        assert main([*args, "--data", str(tiny_store / "data"), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
        assert not out.exists()
    # with --features given too: evaluate still runs the encoders (the closed loop encodes
    # its rendered frames), so a recorded encoder that cannot load is refused as well
    spec = {**FeatureCache(tiny_store / "f").encoder, "weights": "/moved/weights.pt"}
    folder = tmp_path / "shared"
    folder.mkdir()
    models = fake_checkpoints(folder, extras={"image_encoder": spec})
    args = ["evaluate", "--world-model", models["world_model"], "--policy", models["policy"]]
    args += ["--data", str(tiny_store / "data"), "--features", str(tiny_store / "f")]
    out = tmp_path / "e_shared"
    before = (tiny_store / "f" / "cache.json").read_bytes()
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "world_model's encoder: expected an existing weights file" in err[0], (
        err
    )
    assert not out.exists() and (tiny_store / "f" / "cache.json").read_bytes() == before


def test_evaluate_checks_what_each_checkpoint_holds(tmp_path, capsys):
    """Swapped checkpoints, a file that is not one, a folder without one: exit 2, nothing done."""
    fake_checkpoints(tmp_path, step=1)
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    data = tmp_path / "data"
    data.mkdir()
    for wm, policy, expected in (
        ("policy", "world_model", "expected a 'world_model' checkpoint, found kind 'policy'"),
        ("junk.pt", "policy", "world_model: " + str(tmp_path / "junk.pt") + ": not a torch"),
        ("world_model", "data", "policy: no checkpoint at"),
        # a folder of trainings (a main-job run's) names those that hold one
        (
            ".",
            "policy",
            "no checkpoint at " + str(tmp_path / "checkpoint.pt") + "; these "
            "subfolders of it hold one: ['policy', 'world_model']",
        ),
    ):
        args = ["evaluate", "--world-model", str(tmp_path / wm), "--policy", str(tmp_path / policy)]
        assert main([*args, "--data", str(data), "--out", str(tmp_path / "e")]) == 2
        assert expected in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_plan_cast_script_validates_too(tmp_path):
    res = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "plan_cast.py"), "--windows", "0"]
        + ["--out", str(tmp_path / "r")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "error: windows" in res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.slow
def test_a_worker_error_is_one_line_and_the_traceback_is_logged(tmp_path):
    """A policy that cannot be built fails in the training worker: one line, run.log has the rest."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "pijepa_trl", "plan", "--smoke", "--no-progress"]
    cmd += ["--out", str(out), "--policy.model-overrides", '{"transformer": {"dim": 15}}']
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert lines[-1].startswith("pijepa plan: error: ") and "run.log" in lines[-1]
    assert "Traceback" not in res.stderr
    assert "Traceback" in (out / "run.log").read_text()


def test_broken_pipe_ends_quietly(tmp_path):
    store = tmp_path / "store"
    generate = ["navworld", "generate", "--out", str(store), "--episodes", "2"]
    assert main([*generate, "--resolution", "32", "--workers", "1", "--no-progress"]) == 0
    code = (
        "import os, sys\n"
        "r, w = os.pipe(); os.close(r); os.dup2(w, 1)\n"  # stdout: a pipe nobody reads
        "from pijepa_trl.cli import main\n"
        f"sys.exit(main(['data', 'info', {str(store)!r}]))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "BrokenPipe" not in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_finished_training_with_other_settings_is_refused_never_rewritten(tmp_path):
    config = PlanCastConfig.smoke(out=str(tmp_path))
    folder = tmp_path / "policy"
    folder.mkdir()
    write_config(folder, {"policy": config.policy})
    torch.save({"step": config.policy.trainer.steps}, folder / "checkpoint.pt")
    assert training_done(folder, "policy", config.policy)  # same settings: reused
    other = PlanCastConfig.smoke(out=str(tmp_path))
    other.policy.loss_repeats = 3
    other.policy.trainer.lr = 5e-4
    with pytest.raises(ReuseRefused, match=r"policy.loss_repeats: saved=2 asked=3") as e:
        training_done(folder, "policy", other.policy)
    assert "policy.trainer.lr" in str(e.value)
    # runtime settings (progress, logging, device) do not count
    quiet = PlanCastConfig.smoke(out=str(tmp_path), progress=False)
    quiet.policy.trainer.log_every = 7
    assert training_done(folder, "policy", quiet.policy)
    # a checkpoint with no saved config is not trusted either
    (folder / "config.json").unlink()
    with pytest.raises(ReuseRefused, match="no saved config.json"):
        training_done(folder, "policy", config.policy)
    assert (folder / "checkpoint.pt").is_file()


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_store")
    args = ["navworld", "generate", "--out", str(root / "data"), "--episodes", "2"]
    assert main([*args, "--resolution", "32", "--workers", "1", "--no-progress"]) == 0
    encode = ["encode", "--data", str(root / "data"), "--out", str(root / "f"), "--no-progress"]
    encode += ["--encoder", "navworld"]
    assert main(encode) == 0
    return root


def test_evaluate_refuses_a_given_feature_cache_of_another_store_or_encoder(
    tiny_store, tmp_path, capsys
):
    """``--features`` is an input: a cache of another store (the same episode ids, other
    frames) or of another encoder is refused before any work and left as it was
    (evaluating used to encode --data's frames into it, over the other store's latents)."""
    from pijepa_trl.encoders.cache import FeatureCache

    cache = tiny_store / "f"
    other = tmp_path / "other"
    generate = ["navworld", "generate", "--out", str(other), "--episodes", "2", "--seed", "1"]
    assert main([*generate, "--resolution", "32", "--workers", "1", "--no-progress"]) == 0
    learned = tmp_path / "learned_features"  # the tiny store's own cache has random features
    encode = ["encode", "--data", str(tiny_store / "data"), "--encoder", "navworld_learned"]
    assert main([*encode, "--out", str(learned), "--no-progress"]) == 0
    models = fake_checkpoints(tmp_path, extras={"image_encoder": FeatureCache(cache).encoder})
    args = ["evaluate", "--world-model", models["world_model"], "--policy", models["policy"]]
    args += ["--out", str(tmp_path / "e")]
    before = (cache / "cache.json").read_bytes()
    assert main([*args, "--data", str(other), "--features", str(cache)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"expected the feature cache of --data {other}" in err[0]
    assert "encoded from other content" in err[0] and "leave --features out" in err[0]
    data = ["--data", str(tiny_store / "data")]
    assert main([*args, *data, "--policy-features", str(learned)]) == 2
    err = capsys.readouterr().err
    assert "policy_features: expected a feature cache of" in err
    assert "encoder 'navworld', found " in err and "encoded by 'navworld_learned'" in err
    assert (cache / "cache.json").read_bytes() == before
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize(
    "command, expected",
    [
        (["encode", "--encoder", "nope"], "encoder: expected one of"),
        (["encode", "--batch-size", "0"], "batch_size: expected >= 1, found 0"),
        (
            ["encode", "--encoder", "dinov2_vits14"],
            "weights: encoder 'dinov2_vits14' needs weights",
        ),
        (["encode", "--weights", "/no/such.pt"], "weights: expected an existing weights file"),
        (["train-wm", "--steps", "0"], "steps: expected a positive int, found 0"),
        (["train-wm", "--width", "30", "--heads", "4"], "width: expected a multiple of heads"),
        (["train-policy", "--preset", "huge"], "preset: expected one of"),
        (["train-policy", "--batch-size", "-1"], "batch_size: expected a positive int"),
        (["train-policy", "--text-encoder", "t5"], "text encoder 't5' needs weights"),
        (
            ["train-policy", "--text-encoder", "t5", "--text-weights", "/no/such/t5"],
            "expected its weights in an existing folder",
        ),
    ],
)
def test_every_command_checks_its_arguments_first(tiny_store, tmp_path, capsys, command, expected):
    data = ["--data", str(tiny_store / "data"), "--out", str(tmp_path / "out")]
    if command[0] != "encode":
        data += ["--features", str(tiny_store / "f")]
    assert main([*command, *data]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and expected in err and "Traceback" not in err
    assert not (tmp_path / "out" / "checkpoint.pt").exists()
    assert not (tmp_path / "out" / "cache.json").exists()


def test_plan_on_a_store_without_format_reads_the_store(tiny_store, tmp_path, capsys):
    """--data alone means an episode store (the format's documented default), on the
    default and on the smoke base; NavWorld camera flags apply to generated data only."""
    import argparse

    from pijepa_trl.evaluation.cli import add_plan_arguments, plan_config

    parser = argparse.ArgumentParser()
    add_plan_arguments(parser)
    out = ["--out", str(tmp_path / "r")]
    for smoke in ([], ["--smoke"]):
        config = plan_config(parser.parse_args([*smoke, "--data", str(tiny_store / "data"), *out]))
        assert (config.data_format, config.data) == ("store", str(tiny_store / "data"))
        assert plan_config(parser.parse_args([*smoke, *out])).data_format == "navworld"
    import dataclasses

    given_later = dataclasses.replace(PlanCastConfig(), data=str(tiny_store / "data"))
    assert given_later.data_format == "store"
    wide = plan_config(parser.parse_args(["--navworld.fov-deg", "120", *out]))
    assert wide.navworld.generator_options()["expert"].fov_deg == 120.0
    flags = ["plan", "--data", str(tiny_store / "data"), "--navworld.fov-deg", "120", *out]
    assert main(flags) == 2
    assert "camera options apply to generated NavWorld data" in capsys.readouterr().err


def test_the_main_jobs_navworld_has_the_camera_asked(tmp_path):
    import dataclasses

    from pijepa_trl.evaluation.config import NavWorldCamera
    from pijepa_trl.evaluation.pipeline import layout_of
    from pijepa_trl.evaluation.stages import prepare_store
    from pijepa_trl.navworld import generator_config_of, renderer_of

    smoke = PlanCastConfig.smoke(out=str(tmp_path / "r"), progress=False)
    config = dataclasses.replace(
        smoke,
        navworld=NavWorldCamera(fov_deg=120.0),
        budget=dataclasses.replace(smoke.budget, episodes=3),
    )
    store = prepare_store(config, layout_of(config))
    made = generator_config_of(store.root)
    assert (made.fov_deg, made.expert.fov_deg, made.supersample) == (120.0, 120.0, 1)
    # the camera the closed loop renders its tasks with
    assert renderer_of(store.info(0)["metadata"]).config.fov_deg == 120.0


def test_debug_prints_the_traceback(tmp_path, capsys):
    assert main(["plan", "--out", str(tmp_path / "r"), "--windows", "0", "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].endswith("found 0")


@pytest.mark.parametrize(
    "command, owner",
    [
        (["evaluate", "--world-model", "W", "--policy", "W", "--data", "D"], "plan"),
        (["plan"], "world_model"),
        (["plan"], "evaluate"),
        (["encode", "--data", "D"], "plan"),
        (["navworld", "generate", "--episodes", "2"], "plan"),
        (["train-wm", "--data", "D", "--features", "F"], "plan"),
        (["train-policy", "--data", "D", "--features", "F"], "world_model"),
        (["data", "import", "--format", "gnm", "D"], "plan"),
    ],
)
def test_no_command_writes_over_another_commands_folder(
    tiny_store, tmp_path, capsys, command, owner
):
    """A folder holding one command's output (its config.json section) is refused by every
    other command before any work, exit 2, and left byte for byte as it was."""
    out = tmp_path / "taken"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({owner: {"seed": 0}}))
    paths = {"W": str(out), "D": str(tiny_store / "data"), "F": str(tiny_store / "f")}
    args = [paths.get(a, a) for a in command] + ["--out", str(out)]
    if command[0] == "evaluate":
        models = fake_checkpoints(tmp_path, step=1)
        for kind, flag in (("world_model", "--world-model"), ("policy", "--policy")):
            args[args.index(flag) + 1] = models[kind]
    before = sorted(p.name for p in out.iterdir())
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"holds the output of another command ({owner} in its config.json)" in err
    assert sorted(p.name for p in out.iterdir()) == before
    assert json.loads((out / "config.json").read_text()) == {owner: {"seed": 0}}


@pytest.mark.parametrize("into", ["data", "f"])
@pytest.mark.parametrize(
    "command",
    [
        ["evaluate", "--world-model", "W", "--policy", "P", "--data", "D"],
        ["plan"],
        ["encode", "--data", "D"],
        ["navworld", "generate", "--episodes", "2"],
        ["train-wm", "--data", "D", "--features", "F"],
        ["train-policy", "--data", "D", "--features", "F"],
        ["data", "import", "--format", "gnm", "D"],
    ],
    ids=lambda c: c[0] if c[0] != "navworld" else "generate",
)
def test_no_command_writes_into_an_episode_store_or_a_feature_cache(
    tiny_store, tmp_path, capsys, command, into
):
    """A store or a cache need have no config.json (a main-job run's data/ and features/
    have none): each is known by its own marker, and every command but the one that makes
    it refuses it as --out, exit 2, the folder as it was. (`pijepa encode --out` the store
    once wrote its cache.json into it; `pijepa train-wm` trained a world model there.)"""
    own = {"data": ("navworld", "data"), "f": ("encode",)}[into]
    if command[0] in own:
        pytest.skip("the command that makes this folder: its own reuse checks apply")
    copy = tmp_path / "copy"
    shutil.copytree(tiny_store, copy)
    EpisodeStore(copy / "data")  # re-indexes the copy (its index records inodes) once
    out = copy / into
    models = fake_checkpoints(tmp_path, step=1)
    paths = {"D": str(copy / "data"), "F": str(copy / "f")}
    paths |= {"W": models["world_model"], "P": models["policy"]}
    before = _listing(copy)
    assert main([*(paths.get(a, a) for a in command), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    holds = "an episode store (store.json)" if into == "data" else "a feature cache (cache.json)"
    assert len(err) == 1 and f"{out} holds {holds}" in err[0], err
    assert _listing(copy) == before


def _listing(folder) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def test_generated_and_imported_episodes_never_share_a_store(tiny_store, tmp_path, capsys):
    """A NavWorld store (a main-job run's data/ has no config.json) takes no imported
    episodes, an imported store no generated ones, and a NavWorld store of other settings
    names only the settings that differ: exit 2 before any work, the store untouched."""
    from tests.data.datahelpers import write_plain_gnm

    generated = tmp_path / "run_data"  # as a main job leaves its data/: no config.json
    shutil.copytree(tiny_store / "data", generated)
    (generated / "config.json").unlink()
    gnm = write_plain_gnm(tmp_path / "gnm", trajectories=2, length=12, size=(32, 40))
    imported = tmp_path / "imported"
    assert main(["data", "import", "--format", "gnm", str(gnm), "--out", str(imported)]) == 0
    capsys.readouterr()
    before = {f: _listing(f) for f in (generated, imported)}
    assert main(["data", "import", "--format", "gnm", str(gnm), "--out", str(generated)]) == 2
    assert "holds a generated NavWorld store" in capsys.readouterr().err
    generate = ["navworld", "generate", "--episodes", "2", "--resolution", "32"]
    assert main([*generate, "--out", str(imported), "--no-progress"]) == 2
    assert "holds an episode store that NavWorld did not generate" in capsys.readouterr().err
    assert main([*generate, "--seed", "3", "--out", str(generated), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "(seed: saved=0 asked=3)" in err[0], err
    assert {f: _listing(f) for f in (generated, imported)} == before


def test_encode_checks_its_weights_and_options_before_any_work(tiny_store, tmp_path, capsys):
    """Another command's checkpoint given as the encoder's weights, or options it does not
    take: one line, exit 2, no cache."""
    other = tmp_path / "checkpoint.pt"
    torch.save({"format": "pijepa_trl.checkpoint/1", "model": {}}, other)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(SHIPPED_WEIGHTS.read_bytes()[:1000])  # a copy cut short
    for encoder, weights, expected in (
        ("navworld_learned", other, "found 'pijepa_trl.checkpoint/1'"),
        ("navworld_learned", corrupt, "found a file that does not load (RuntimeError:"),
        ("dinov2_vits14", corrupt, "expected a PyTorch or safetensors checkpoint"),
    ):
        out = tmp_path / f"f_{encoder}_{weights.stem}"
        args = ["encode", "--data", str(tiny_store / "data"), "--out", str(out)]
        assert main([*args, "--encoder", encoder, "--weights", str(weights)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"pijepa encode: error: {weights}: "), err
        assert expected in err[0], err
        assert not out.exists()
    # options the encoder does not take, likewise (before: exit 1, a run.log in a new cache)
    out = tmp_path / "f_options"
    args = ["encode", "--data", str(tiny_store / "data"), "--out", str(out)]
    assert main([*args, "--options", '{"grid": [2, 2]}']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "encoder 'navworld_learned': unknown options ['grid']" in err[0], err
    assert main([*args, "--encoder", "navworld", "--options", '{"image_size": -4}']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "image_size" in err[0], err
    assert not out.exists()


def test_encode_refuses_a_cache_of_another_store_or_encoder_before_loading_one(
    tiny_store, tmp_path, capsys
):
    """A main job's feature cache (no config.json) is checked against the store and the
    encoder asked before an encoder is loaded: exit 2, the cache untouched (no run.log)."""
    cache = tmp_path / "features"  # as a main job leaves its features/: no config.json
    shutil.copytree(tiny_store / "f", cache)
    (cache / "config.json").unlink()
    other = tmp_path / "other"
    generate = ["navworld", "generate", "--out", str(other), "--episodes", "3", "--seed", "1"]
    assert main([*generate, "--resolution", "32", "--workers", "1", "--no-progress"]) == 0
    before = _listing(cache)
    for data, encoder, expected in (
        (other, "navworld", "episode_ids differs from this run (2 episodes vs 3)"),
        (tiny_store / "data", "navworld_learned", "encoder name differs"),
    ):
        args = ["encode", "--data", str(data), "--out", str(cache), "--encoder", encoder]
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
    assert _listing(cache) == before  # no run.log either


def test_plan_and_evaluate_refuse_a_store_too_short_for_their_windows_before_encoding(
    tmp_path, capsys
):
    """Episodes shorter than the windows the stages read used to fail the world model's
    training after every frame was encoded; now exit 2 before any work."""
    from tests.data.datahelpers import write_plain_gnm

    gnm = write_plain_gnm(tmp_path / "gnm", trajectories=4, length=7, size=(32, 40))
    store = tmp_path / "store"
    args = ["data", "import", "--format", "gnm", str(gnm), "--out", str(store)]
    assert main([*args, "--min-length", "2", "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "run"
    assert main(["plan", "--smoke", "--data", str(store), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the world model's training reads windows of 11 frames" in err[0]
    assert "the longest 7 steps" in err[0]
    assert not (out / "features").exists()
    models = fake_checkpoints(tmp_path, model_config={"window": 3})
    args = ["evaluate", "--data", str(store), "--out", str(tmp_path / "e")]
    args += ["--world-model", models["world_model"], "--policy", models["policy"]]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the open-loop evaluation reads windows of 11 frames" in err[0]
    assert "in split 'val'" in err[0] and not (tmp_path / "e").exists()


def test_a_run_folder_is_never_rerun_on_other_data(tiny_store, tmp_path, capsys):
    """A run's trainings were made from its data: another format, or another store's
    episodes (the same ids, other frames), is refused before any work (the job used to
    encode the new store over the run's features, keep its models and write its results
    over the run's); the same store at another path is the same run."""
    from pijepa_trl.evaluation.pipeline import layout_of
    from pijepa_trl.evaluation.stages import check_run_data

    run = tmp_path / "run"
    (run / "world_model").mkdir(parents=True)
    (run / "world_model" / "checkpoint.pt").write_bytes(b"")  # a training exists
    shutil.copytree(tiny_store / "f", run / "features" / "navworld")  # the store's own cache
    store = tiny_store / "data"
    (run / "config.json").write_text(json.dumps({"plan": {"data": str(store), "format": None}}))
    moved = tmp_path / "moved"
    shutil.copytree(store, moved)
    other = tmp_path / "other"
    generate = ["navworld", "generate", "--out", str(other), "--episodes", "2", "--seed", "1"]
    assert main([*generate, "--resolution", "32", "--workers", "1", "--no-progress"]) == 0
    capsys.readouterr()
    before = _listing(run)
    for data in (store, moved):  # the same store, where it was or moved: the same run
        config = PlanCastConfig.smoke(out=str(run), encoder="navworld", data=str(data))
        check_run_data(config, layout_of(config))
    for flags, expected in (
        ((), "holds a run made from store data"),
        (("--data", str(other)), "holds a run trained on another store"),
    ):
        assert main(["plan", "--smoke", "--out", str(run), "--encoder", "navworld", *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
    assert _listing(run) == before
    from tests.data.datahelpers import write_plain_gnm

    gnm = [write_plain_gnm(tmp_path / f"gnm{i}", trajectories=2, length=12) for i in range(2)]
    (run / "config.json").write_text(json.dumps({"plan": {"data": str(gnm[0]), "format": "gnm"}}))
    for data, refused in ((gnm[0], False), (gnm[1], True)):
        config = PlanCastConfig.smoke(out=str(run), data=str(data), format="gnm")
        if refused:
            with pytest.raises(ReuseRefused, match=f"holds a run made from {gnm[0]}"):
                check_run_data(config, layout_of(config))
        else:
            check_run_data(config, layout_of(config))


def test_a_training_folder_is_never_resumed_or_reported_on_other_data(tiny_store, tmp_path, capsys):
    """train-wm / train-policy into a folder trained on another store (or another encoder's
    latents) with the same settings: a finished training used to be reported as trained on
    the new data, a started one resumed on it. Older checkpoints (no digest) pass."""
    from pijepa_trl.encoders.cache import FeatureCache
    from pijepa_trl.training.inputs import check_same_inputs, inputs_digest

    other = tmp_path / "other"
    generate = ["navworld", "generate", "--out", str(other), "--episodes", "2", "--seed", "1"]
    assert main([*generate, "--resolution", "32", "--workers", "1", "--no-progress"]) == 0
    encode = ["encode", "--data", str(other), "--out", str(tmp_path / "of"), "--no-progress"]
    encode += ["--encoder", "navworld"]
    assert main(encode) == 0
    capsys.readouterr()
    ours, theirs = FeatureCache(tiny_store / "f"), FeatureCache(tmp_path / "of")
    assert inputs_digest(ours) != inputs_digest(theirs)
    models = fake_checkpoints(tmp_path, extras={"inputs_digest": inputs_digest(ours)})
    for kind in ("world_model", "policy"):
        check_same_inputs(models[kind], ours)
        with pytest.raises(ReuseRefused, match="was trained on other data"):
            check_same_inputs(models[kind], theirs)
    (tmp_path / "old").mkdir()
    fake_checkpoints(tmp_path / "old", extras={})
    check_same_inputs(tmp_path / "old" / "world_model", theirs)
    command = ["train-wm", "--data", str(other), "--features", str(tmp_path / "of")]
    assert main([*command, "--out", models["world_model"]]) == 2
    assert "was trained on other data" in capsys.readouterr().err
