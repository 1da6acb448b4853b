import subprocess
import sys
from pathlib import Path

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


def test_cli_bad_arguments(tmp_path, capsys):
    assert main(["navworld", "generate", "--out", str(tmp_path / "e"), "--episodes", "0"]) == 1
    assert "episodes" in capsys.readouterr().err
    assert (
        main(
            [
                "navworld",
                "generate",
                "--out",
                str(tmp_path / "e"),
                "--episodes",
                "2",
                "--resolution",
                "65",
            ]
        )
        == 1
    )
    assert "resolution" in capsys.readouterr().err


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
