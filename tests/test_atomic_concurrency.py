"""Two writers of one atomic directory at once (two `drivepose bench` runs writing pose set `selected`): each puts
a complete folder in place and neither fails; the old `os.replace(tmp, target)` after an existence check failed with
'Directory not empty' when the other writer's folder appeared in between."""
import threading

import pytest

from drivepose.atomic import atomic_directory


def test_concurrent_overwriting_writers_all_succeed_and_leave_one_complete_folder(tmp_path):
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
