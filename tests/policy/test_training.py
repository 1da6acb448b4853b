import csv
import dataclasses

import numpy as np
import pytest
import torch

from pijepa_trl import keys
from pijepa_trl.encoders import load_text_encoder
from pijepa_trl.normalization import BoundsNormalizer
from pijepa_trl.policy.data import PolicyBatchSampler, dataset_of
from pijepa_trl.policy.train import PolicyTrainingConfig, load_policy, train_policy
from pijepa_trl.training import TrainerConfig
from tests.policy.synthetic import FakeCache, make_store, tiny_overrides, torch_gen


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_store(tmp_path_factory.mktemp("store"))


def _norm():
    return BoundsNormalizer(
        low=torch.tensor([0.0, -1.0, -0.3, 0.9]), high=torch.tensor([1.5, 1.0, 0.3, 1.0])
    )


@pytest.mark.parametrize("history", [1, 2])
def test_batch_sampler_shapes_and_mixture(data, history):
    store, cache = data
    text = load_text_encoder("navworld", length=6, dim=8)
    sampler = PolicyBatchSampler(
        store=store,
        cache=cache,
        normalizer=_norm(),
        text_encoder=text,
        horizon=4,
        history=history,
        weights={"original": 1.0, "counterfactual": 3.0},
        batch_size=64,
    )
    td = sampler(torch_gen(0))
    latent_key = keys.LATENT if history == 1 else keys.LATENT_CONTEXT
    lat_shape = (64, 4, 6) if history == 1 else (64, history, 4, 6)
    assert td[latent_key].shape == lat_shape
    assert td[keys.POLICY_TARGET].shape == (64, 4, 4) and td[keys.POLICY_TARGET].abs().max() <= 1
    assert td[keys.INSTRUCTION_TOKENS].shape == (64, 6, 8)
    if history == 2:  # a window starting at frame 0 has its first history frame padded
        first = sampler.batch(torch.tensor([[0, 0]]), ["turn left"])
        assert first[keys.HISTORY_MASK].tolist() == [[False, True]]
    windows = sampler.sample_windows(4000, torch_gen(1))
    cf = sum(dataset_of(store.info(e)) == "counterfactual" for e in windows[:, 0].tolist())
    assert 0.7 < cf / 4000 < 0.8  # weight 3 : 1
    again = sampler(torch_gen(0))
    assert torch.equal(again[keys.POLICY_TARGET], td[keys.POLICY_TARGET])


def test_sampler_rejects_episodes_without_instructions(tmp_path):
    import numpy as np

    from pijepa_trl.data.episodes import Episode, EpisodeStore, write_episode

    write_episode(tmp_path, Episode("e", np.zeros((6, 2, 2, 3), np.uint8), np.zeros((6, 3)), []))
    store = EpisodeStore(tmp_path)
    with pytest.raises(ValueError, match="empty instruction list"):
        PolicyBatchSampler(
            store=store,
            cache=FakeCache([np.zeros((6, 4, 6), np.float32)]),
            normalizer=_norm(),
            text_encoder=load_text_encoder("navworld"),
            horizon=3,
        )


def _train_small(data, out, **options):
    store, cache = data
    cfg = PolicyTrainingConfig(
        horizon=4,
        diffusion_steps=8,
        model_overrides=tiny_overrides(),
        loss_repeats=4,
        counterfactual_weight=2.0,
        **options,
    )
    tcfg = TrainerConfig(
        steps=250,
        batch_size=32,
        lr=3e-3,
        warmup_steps=10,
        out_dir=str(out),
        progress=False,
        logger="csv",
        log_every=50,
    )
    text = load_text_encoder("navworld", length=6, dim=16)
    cfg = dataclasses.replace(cfg, trainer=tcfg)
    module, result = train_policy(store=store, features=cache, config=cfg, text_encoder=text)
    return module, result, out


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    return _train_small(data, tmp_path_factory.mktemp("run"))


def test_training_writes_a_loadable_checkpoint(trained, data):
    module, result, out = trained
    assert result["step"] == 250 and (out / "checkpoint.pt").is_file()
    assert "loss_diffusion" in result["eval"]
    store, cache = data
    loaded = load_policy(out, text_encoder=load_text_encoder("navworld", length=6, dim=16))
    td = {keys.LATENT: torch.from_numpy(cache.latent(0)[:1])}
    from tensordict import TensorDict

    a = module(TensorDict({**td, keys.INSTRUCTION: "turn left"}, [1]), generator=torch_gen(3))
    b = loaded(TensorDict({**td, keys.INSTRUCTION: "turn left"}, [1]), generator=torch_gen(3))
    assert torch.allclose(a[keys.ACTION_CHUNKS], b[keys.ACTION_CHUNKS], atol=1e-5)
    with pytest.raises(ValueError, match="text_encoder"):
        load_policy(out, text_encoder=load_text_encoder("navworld", length=6, dim=8))


def _assert_follows_left_forward_right(module, data):
    from tensordict import TensorDict

    store, cache = data
    val = store.indices("val")[0]  # a start observation shared by three instructions
    latent = torch.from_numpy(cache.latent(val)[0]).expand(3, -1, -1)
    td = TensorDict({keys.LATENT: latent}, [3])
    td[keys.INSTRUCTION] = ["turn left", "go forward", "turn right"]
    module.num_samples = 8
    mean = module(td, generator=torch_gen(0))[keys.ACTION_CHUNK_MEAN]  # (3, H, 4)
    final_lateral = mean[:, :, 1].sum(-1)  # start-frame y: left positive
    print("final lateral", final_lateral.tolist())
    assert final_lateral[0] > final_lateral[1] + 0.1 > final_lateral[2] + 0.2, final_lateral


def test_trained_policy_follows_the_instruction(trained, data):
    _assert_follows_left_forward_right(trained[0], data)


def test_v_prediction_policy_trains_reloads_and_follows(data, tmp_path):
    module, result, out = _train_small(data, tmp_path, diffusion_prediction="v")
    assert module.policy.config.head.prediction == "v"
    again = load_policy(out, text_encoder=load_text_encoder("navworld", length=6, dim=16))
    assert again.policy.config.head.prediction == "v"
    _assert_follows_left_forward_right(again, data)
    with pytest.raises(ValueError, match="diffusion_prediction"):
        PolicyTrainingConfig(diffusion_prediction="x0")


def test_instruction_following_report_and_csv(trained, data, tmp_path):
    from pijepa_trl.policy.report import (
        counterfactual_starts,
        instruction_following_report,
        open_loop_ate,
        write_instruction_following_csv,
    )

    module, _, _ = trained
    store, cache = data
    assert len(counterfactual_starts(store, "val")) == 3
    rows = instruction_following_report(module, store, cache, split="val")
    by = {r.behaviour: r for r in rows}
    assert set(by) == {"turn_left", "turn_right", "forward", "all"}
    assert by["all"].n == 6 and all(0 <= r.accuracy <= 1 for r in rows)
    assert by["turn_left"].accuracy >= 0.75 and by["turn_right"].accuracy >= 0.75, rows
    # a checker that never agrees gives 0
    zero = instruction_following_report(module, store, cache, checker=lambda *a: False)
    assert all(r.accuracy == 0 for r in zero)
    # driving straight ahead never turns: the turn cases are all of them, and their accuracy
    # is the behaviour's
    for b in ("turn_left", "turn_right"):
        assert by[b].straight_accuracy == 0 and by[b].turn_n == by[b].n
        assert by[b].turn_accuracy == pytest.approx(by[b].accuracy)
    # a checker that accepts only chunks without a heading change: straight ahead always
    # follows, so no case is left where it does not
    straight_only = instruction_following_report(
        module,
        store,
        cache,
        checker=lambda info, start, poses: bool(np.allclose(poses[:, 2], start[2])),
    )
    assert all(r.straight_accuracy == 1 and r.turn_n == 0 for r in straight_only)
    assert all(r.turn_accuracy is None for r in straight_only)
    # each behaviour's 3 val episodes hold 2 paraphrases each; the interval resamples episodes
    assert by["all"].episodes == 3 and by["all"].n == 6
    for r in rows:
        assert r.accuracy_low <= r.accuracy <= r.accuracy_high
    assert zero[0].accuracy_low == zero[0].accuracy_high == 0
    write_instruction_following_csv(tmp_path / "if.csv", rows + straight_only[:1])
    table = list(csv.reader((tmp_path / "if.csv").open()))
    assert table[0] == [
        "behaviour",
        "n",
        "accuracy",
        "straight_accuracy",
        "turn_n",
        "turn_accuracy",
        "episodes",
        "accuracy_low",
        "accuracy_high",
    ]
    assert len(table) == len(rows) + 2
    assert table[-1][4:6] == ["0", ""]  # no turn case: an empty cell
    ate = open_loop_ate(module, store, cache, split="val", count=12, seed=0)
    assert ate["policy"]["ate_xy_final"]["n"] == 12
    assert ate["policy"]["ate_xy_final"]["mean"] < ate["straight"]["ate_xy_final"]["mean"]


def test_report_without_counterfactual_pairs_is_a_clear_error(trained, data):
    from pijepa_trl.policy.report import instruction_following_report

    module, _, _ = trained
    store, cache = data
    with pytest.raises(ValueError, match="counterfactual"):
        instruction_following_report(module, store, cache, split="test")


def test_input_reliance_names_the_inputs_the_policy_acts_on(trained, data):
    import copy

    from pijepa_trl.policy.report import input_reliance

    module, _, _ = trained
    store, cache = data
    kw = dict(split="val", batches=2, batch_size=32, repeats=2, seed=3)
    out = input_reliance(module, store, cache, **kw)
    assert set(out) == {"loss", "loss_latents_swapped", "loss_instructions_swapped", "windows"}
    assert out["windows"] == 64 and input_reliance(module, store, cache, **kw) == out
    # the synthetic chunks follow the words (the frames are noise): swapping them costs most
    assert out["loss_instructions_swapped"] > 2 * out["loss"], out
    assert out["loss_latents_swapped"] != pytest.approx(out["loss"], rel=1e-6)  # swapped: it moves
    # a policy blind to the frames (or to the words) by construction loses nothing when
    # they are swapped: the same noise scores every variant
    for layer, key in (
        ("obs_proj", "loss_latents_swapped"),
        ("text_proj", "loss_instructions_swapped"),
    ):
        blind = copy.deepcopy(module)
        with torch.no_grad():
            getattr(blind.policy, layer).weight.zero_()
            getattr(blind.policy, layer).bias.zero_()
        res = input_reliance(blind, store, cache, **kw)
        assert res[key] == pytest.approx(res["loss"], rel=1e-6), (layer, res)
    assert module.policy.obs_proj.weight.abs().sum() > 0  # the fixture is untouched


def test_instruction_dropout_policy_reloads_and_follows_with_guidance(trained, data, tmp_path):
    module, result, out = _train_small(data, tmp_path, instruction_dropout=0.2)
    assert module.policy.config.instruction_dropout == 0.2
    text = load_text_encoder("navworld", length=6, dim=16)
    guided = load_policy(out, text_encoder=text, guidance=2.0)
    assert guided.guidance == 2.0 and hasattr(guided.policy, "null_instruction")
    _assert_follows_left_forward_right(guided, data)
    with pytest.raises(ValueError, match="needs a policy trained with instruction dropout"):
        load_policy(trained[2], text_encoder=text, guidance=2.0)
    with pytest.raises(ValueError, match="instruction_dropout: expected a probability"):
        PolicyTrainingConfig(instruction_dropout=-0.1)


def test_training_with_readout_regression_logs_its_term_and_reloads(data, tmp_path):
    store, cache = data
    cfg = PolicyTrainingConfig(
        horizon=4,
        diffusion_steps=8,
        model_overrides=tiny_overrides(),
        readout_regression=1.0,
        trainer=TrainerConfig(
            steps=30, batch_size=16, out_dir=str(tmp_path), progress=False, logger="csv"
        ),
    )
    text = load_text_encoder("navworld", length=6, dim=16)
    module, result = train_policy(store=store, features=cache, config=cfg, text_encoder=text)
    assert result["train"]["loss_readout_regression"] > 0
    assert result["train"]["loss"] == pytest.approx(
        result["train"]["loss_diffusion"] + result["train"]["loss_readout_regression"]
    )
    again = load_policy(result["checkpoint"], device="cpu")
    assert again.policy.config.readout_regression == 1.0
    state = module.policy.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in again.policy.state_dict().items())
