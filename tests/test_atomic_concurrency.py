"""Two writers of one atomic directory at once (two `drivepose bench` runs writing pose set `selected`): each puts
a complete folder in place and neither fails; the old `os.replace(tmp, target)` after an existence check failed with
'Directory not empty' when the other writer's folder appeared in between."""
import threading

import pytest

from drivepose import atomic
from drivepose.atomic import atomic_directory


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "move-aside"])
def test_concurrent_overwriting_writers_all_succeed_and_leave_one_complete_folder(tmp_path, monkeypatch, exchange):
    if not exchange:  # a system without renameat2(RENAME_EXCHANGE)
        monkeypatch.setattr(atomic, "_exchange", lambda a, b: None)
    target = tmp_path / "selected"
    errors = []

    def writer(k):
        for i in range(200):
            try:
                with atomic_directory(target, overwrite=True) as tmp:
                    (tmp / "a.txt").write_text(f"{k}-{i}")
                    (tmp / "b.txt").write_text(f"{k}-{i}")
            except Exception as e:  # noqa: BLE001 - collected and asserted below
                errors.append(repr(e))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert (target / "a.txt").read_text() == (target / "b.txt").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["selected"]  # no temporary or trash folder left


def test_without_overwrite_an_existing_target_is_refused_and_kept(tmp_path):
    target = tmp_path / "scene"
    with atomic_directory(target) as tmp:
        (tmp / "x").write_text("first")
    with pytest.raises(FileExistsError):
        with atomic_directory(target) as tmp:
            (tmp / "x").write_text("second")
    assert (target / "x").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_an_overwritten_folder_is_never_missing(tmp_path):
    """With an atomic swap a reader (or a process killed mid-swap) always finds a complete folder."""
    if atomic._exchange(tmp_path / "none-a", tmp_path / "none-b") is None:
        pytest.skip("no renameat2(RENAME_EXCHANGE) here")
    target = tmp_path / "pose_set"
    with atomic_directory(target) as tmp:
        (tmp / "pose_set.json").write_text("0")
    done, missing = threading.Event(), []

    def reader():
        while not done.is_set():
            if not (target / "pose_set.json").is_file():
                missing.append(1)

    t = threading.Thread(target=reader)
    t.start()
    for i in range(300):
        with atomic_directory(target, overwrite=True) as tmp:
            (tmp / "pose_set.json").write_text(str(i))
    done.set()
    t.join()
    assert missing == [] and (target / "pose_set.json").read_text() == "299"
