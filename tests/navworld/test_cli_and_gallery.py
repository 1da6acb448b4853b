import json
import subprocess
import sys
from pathlib import Path

import pytest

from pijepa_trl.cli import main
from pijepa_trl.data.episodes import EpisodeStore

ROOT = Path(__file__).resolve().parents[2]


def test_cli_generate(tmp_path, capsys):
    rc = main(
        [
            "navworld",
            "generate",
            "--out",
            str(tmp_path / "d"),
            "--episodes",
            "3",
            "--seed",
            "1",
            "--resolution",
            "32",
            "--workers",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert len(EpisodeStore(tmp_path / "d")) == 3
    assert '"written": 3' in capsys.readouterr().out
    saved = json.loads((tmp_path / "d" / "config.json").read_text())["navworld_generate"]
    assert saved["generator"]["episodes"] == 3 and saved["generator"]["resolution"] == 32
    # same settings (other workers, progress): resumed; other settings: refused up front
    base = ["navworld", "generate", "--out", str(tmp_path / "d"), "--no-progress"]
    assert main([*base, "--episodes", "3", "--seed", "1", "--resolution", "32"]) == 0
    assert '"skipped": 3' in capsys.readouterr().out
    assert main([*base, "--episodes", "3", "--seed", "2", "--resolution", "32"]) == 2
    assert "generator.seed: saved=1 asked=2" in capsys.readouterr().err


def test_cli_bad_arguments(tmp_path, capsys):
    """Refused before any work: one ``error:`` line, exit status 2, no folder made."""
    out = ["navworld", "generate", "--out", str(tmp_path / "e")]
    for flags, expected in [
        (["--episodes", "0"], "episodes: expected an int >= 1, found 0"),
        (["--episodes", "2", "--resolution", "65"], "resolution: expected one of"),
        (["--workers", "0"], "workers: expected none or 1 to"),
    ]:
        assert main([*out, *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error:" in err[0] and expected in err[0]
    assert not (tmp_path / "e").exists()
    with pytest.raises(SystemExit) as e:  # argparse's own: not an int
        main([*out, "--episodes", "x"])
    assert e.value.code == 2 and "expected int, found 'x'" in capsys.readouterr().err


def test_gallery_smoke(tmp_path):
    out = tmp_path / "gallery"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "navworld_gallery.py"),
            "--out",
            str(out),
            "--worlds",
            "1",
            "--groups",
            "1",
            "--resolution",
            "32",
            "--views",
            "6",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "world_0.png").stat().st_size > 1000
    assert (out / "views.png").stat().st_size > 1000


def test_gallery_refuses_an_episode_store_as_out(tmp_path):
    (tmp_path / "store.json").write_text("{}")  # its PNGs once landed beside the episodes
    script = str(ROOT / "examples" / "navworld_gallery.py")
    proc = subprocess.run(
        [sys.executable, script, "--out", str(tmp_path)], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "holds an episode store (store.json)" in proc.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["store.json"]
