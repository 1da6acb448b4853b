"""One pijepa command per output folder: a second one is refused at once and changes nothing."""

import errno
import os
import signal
import sys

import pytest

from pijepa_trl import folder_lock as folder_lock_module
from pijepa_trl.cli import main
from pijepa_trl.data.episodes import EpisodeStore
from pijepa_trl.folder_lock import FolderInUse, file_lock, folder_lock

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="flock is POSIX")


def _listing(folder) -> dict:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


@pytest.fixture
def generated(tmp_path):
    """(store folder, the command that generated it): a tiny NavWorld store."""
    store = tmp_path / "store"
    generate = ["navworld", "generate", "--out", str(store), "--episodes", "2"]
    generate += ["--resolution", "32", "--workers", "1", "--no-progress"]
    assert main(generate) == 0
    return store, generate


def test_a_second_command_on_a_folder_in_use_is_refused_and_changes_nothing(
    generated, holder, capsys
):
    out, generate = generated
    before = _listing(out)
    proc = holder(out)
    assert main(generate) == 2  # the same command again (a resume) while one runs
    assert "is in use by another pijepa command" in capsys.readouterr().err
    assert _listing(out) == before
    # the lock dies with its process, even killed: the next command runs
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert main(generate) == 0
    assert len(EpisodeStore(out)) == 2


def test_a_folder_being_written_is_not_read_and_one_being_read_is_not_written(
    generated, tmp_path, holder, capsys
):
    store, generate = generated
    encode = ["encode", "--data", str(store), "--out", str(tmp_path / "f"), "--no-progress"]
    encode += ["--encoder", "navworld"]
    writer = holder(store)  # e.g. an import or a generation still running into it
    assert main(encode) == 2
    assert "data: " in (err := capsys.readouterr().err) and "is being written" in err
    assert not (tmp_path / "f").exists()
    writer.kill()
    writer.wait()
    holder(store, "read")  # another command reads it: reading too is fine, writing is not
    assert main(encode) == 0
    assert main(generate) == 2
    assert "is in use by another pijepa command" in capsys.readouterr().err


def test_pool_and_evaluate_do_not_read_folders_being_written(tmp_path, holder, capsys):
    """The runs of ``pool``, the trainings of ``evaluate``: inputs, read only when no command
    writes them (a main job still running, a training still training)."""
    run = tmp_path / "run"
    holder(run)
    assert main(["pool", str(run), str(tmp_path / "other")]) == 2
    assert "runs: " in (err := capsys.readouterr().err) and "is being written" in err
    args = ["evaluate", "--world-model", str(run), "--policy", str(run), "--data", str(run)]
    assert main([*args, "--out", str(tmp_path / "eval")]) == 2
    assert "is being written" in capsys.readouterr().err
    assert not (tmp_path / "eval").exists()


def test_a_refused_argument_leaves_no_output_folder(tmp_path, capsys):
    out = tmp_path / "new" / "run"
    assert main(["plan", "--out", str(out), "--windows", "0"]) == 2
    assert "windows" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_the_lock_in_one_process(tmp_path):
    with folder_lock(tmp_path / "a") as folder:
        assert folder.is_dir()
        # another open of it is another holder, even in this process
        with pytest.raises(FolderInUse, match="in use"), folder_lock(folder):
            pass
        (folder / "x").write_text("kept")
    assert (tmp_path / "a" / "x").read_text() == "kept"  # a folder with output stays
    with folder_lock(tmp_path / "a"):  # released
        pass
    with folder_lock(tmp_path / "b" / "c"):
        pass
    assert not (tmp_path / "b").exists()  # made for the lock alone, removed again
    (tmp_path / "f").write_text("")
    with (
        pytest.raises(FileExistsError, match="expected a folder, found"),
        folder_lock(tmp_path / "f"),
    ):
        pass


def test_train_encoder_locks_its_file_not_a_folder(tmp_path, holder, capsys):
    """``train-encoder --out enc.pt`` writes one file atomically: no folder named enc.pt is
    made for a lock, the folder holding it may be in use by another command, and a
    refused command leaves no lock file."""
    holder(tmp_path)
    args = ["train-encoder", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "e.pt")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "none" in err and "in use" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    holder(tmp_path / "f.pt", "file")  # another command training f.pt
    args[-1] = str(tmp_path / "f.pt")
    assert main(args) == 2
    assert "being written by another pijepa command" in capsys.readouterr().err


def test_the_file_lock_in_one_process(tmp_path):
    out = tmp_path / "enc.pt"
    with file_lock(out):
        assert (tmp_path / "enc.pt.lock").is_file()
        with pytest.raises(FolderInUse, match=r"enc\.pt is being written"), file_lock(out):
            pass
        assert (tmp_path / "enc.pt.lock").is_file()  # the refused one leaves it to its holder
    assert not (tmp_path / "enc.pt.lock").exists()
    with file_lock(tmp_path / "missing" / "enc.pt"):  # no folder: nothing to lock in
        pass
    assert not (tmp_path / "missing").exists()


def test_a_lock_file_removed_before_it_was_locked_is_not_held(tmp_path, monkeypatch):
    """Its holder removed it between our open and our lock: the path names another file,
    and the lock counts only on the file there now."""
    path = tmp_path / "enc.pt.lock"
    real, calls = folder_lock_module.fcntl.flock, []

    def flock_after_removal(fd, how):
        if not calls:
            path.unlink()  # the holder's release, in between
        calls.append(fd)
        return real(fd, how)

    monkeypatch.setattr(folder_lock_module.fcntl, "flock", flock_after_removal)
    fd = folder_lock_module._locked_file(path)
    assert len(calls) == 2 and fd == calls[1]
    assert os.fstat(fd).st_ino == os.stat(path).st_ino
    os.close(fd)


def test_a_file_system_without_locks_runs_unlocked_and_leaves_no_lock_file(tmp_path, monkeypatch):
    def no_locks(fd, how):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(folder_lock_module.fcntl, "flock", no_locks)
    with pytest.warns(UserWarning, match="cannot lock it"), file_lock(tmp_path / "enc.pt"):
        pass
    assert list(tmp_path.iterdir()) == []
