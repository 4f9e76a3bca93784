"""observenet.provenance: the command line as a user types it, and run_info.json across starts."""

import json

from observenet import provenance
from observenet.provenance import RunInfo, command_line, short_commit

PKG = provenance.PACKAGE_ROOT


def test_the_command_line_is_the_one_a_user_types():
    assert command_line([str(PKG / "evaluate.py"), "suite=full", "drivers=[dwa,observenet]"]) == \
        "python -m observenet.evaluate suite=full 'drivers=[dwa,observenet]'"
    assert command_line([str(PKG / "data" / "generate.py"), "seed=1"]) == "python -m observenet.data.generate seed=1"
    assert command_line([str(PKG / "weights" / "__main__.py"), "list"]) == "python -m observenet.weights list"
    assert command_line(["train.py", "horizon=2s"]) == "python train.py horizon=2s"


def test_short_commit_keeps_the_dirty_mark():
    assert short_commit("ffd0567d03f1294a824c14ab3314c8dba6c51f37") == "ffd0567"
    assert short_commit("ffd0567d03f1294a824c14ab3314c8dba6c51f37-dirty") == "ffd0567-dirty"
    assert short_commit(None) is None


def test_run_info_keeps_the_first_command_and_every_start(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", [str(PKG / "evaluate.py"), "seeds=20"])
    RunInfo(tmp_path).start()
    monkeypatch.setattr("sys.argv", [str(PKG / "evaluate.py"), "seeds=20", "workers=2"])
    info = RunInfo(tmp_path)
    info.start(note=1)
    info.add_fit_wall(2.5)
    info.add_fit_wall(1.0)
    data = json.loads((tmp_path / "run_info.json").read_text())
    assert data["command"] == "python -m observenet.evaluate seeds=20"
    assert [s["command"] for s in data["starts"]] == ["python -m observenet.evaluate seeds=20",
                                                     "python -m observenet.evaluate seeds=20 workers=2"]
    assert data["note"] == 1 and data["train_wall_s"] == 3.5
    assert [p.name for p in tmp_path.iterdir()] == ["run_info.json"]  # no temporary file left
    (tmp_path / "run_info.json").write_text("{not json")
    assert RunInfo(tmp_path).data == {}  # unreadable: starts afresh
