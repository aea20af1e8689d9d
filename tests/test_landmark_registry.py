"""The landmark-log reader registry (slam.datasets.registry)."""
from __future__ import annotations

import pytest

from slam.datasets.registry import DATASETS, READERS, load_dataset, reader_for


def test_names_and_paths_find_their_reader(tmp_path):
    assert set(DATASETS) == {"plaza1", "plaza2", "mrclam7", "victoria"}
    assert {r.kind for r in READERS} == {"plaza", "mrclam", "victoria"}
    assert reader_for("PLAZA2").kind == "plaza" and reader_for("mrclam7").kind == "mrclam"
    d = tmp_path / "clam"
    d.mkdir()
    (d / "Robot1_Odometry.dat").write_text("")
    assert reader_for(d).kind == "mrclam"
    f = tmp_path / "vp.txt"
    f.write_text("")
    assert reader_for(f).kind == "victoria"
    with pytest.raises(FileNotFoundError, match="not one of"):
        reader_for(tmp_path / "nothing_here")
    with pytest.raises(ValueError, match="cannot tell its format"):
        reader_for(tmp_path)


def test_load_by_name_and_robot_only_where_there_are_robots():
    log = load_dataset("mrclam7", robot=2)
    assert log.name == "mrclam7-robot2" and len(log.times) > 100
    assert load_dataset("plaza2").name.startswith("plaza2")
    with pytest.raises(ValueError, match="no robots"):
        load_dataset("plaza2", robot=3)
