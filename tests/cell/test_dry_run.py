"""Whole-cell dry runs on the twins: every part scanned, matched, picked, stamped and accounted for."""

import json

import pytest
from cellrig import DEMO, make_run, run_to_end

from cell.cli import main


@pytest.mark.parametrize("seed, wires", [(3, True), (11, False)], ids=["wires", "in-process"])
def test_ten_part_dry_run_stamps_every_part(tmp_path, seed, wires):
    report = run_to_end(make_run(tmp_path, parts=10, seed=seed, wires=wires))
    assert report["wires"]["trigger"].startswith("serial over a pty" if wires else "in-process")
    assert report["final_state"] == "Complete", report["final_cause"]
    assert report["parts"] == 10 and report["stamped"] == 10
    assert report["rejected"] == report["missed"] == report["uncertain"] == report["in_progress"] == 0
    assert report["accounted"]
    gt = report["ground_truth"]
    assert gt["stamped_ok"] == 10 and gt["stamped_defective"] == 0 and gt["double_stamped"] == 0
    assert gt["by_state"]["output"] == 10
    assert report["type_correct"] == 10
    assert report["pose_error_mm"]["p95"] < 0.5 and report["pose_error_deg"]["p95"] < 0.5
    assert report["pick_success_rate"] == 1.0
    assert {p["recipe"] for p in report["per_part"]} == {"blank_100x100x5", "l_bracket_80x50x40"}
    # the cycle is a real sequence of timed moves, not instantaneous
    assert 5.0 < report["cycle_time_s"]["median"] < 60.0


def test_cli_dry_run_writes_the_report_with_stable_keys(tmp_path, capsys):
    path = tmp_path / "report.json"
    code = main(["dry-run", str(DEMO), "--parts", "2", "--speed", "50", "--report", str(path),
                 "--db", str(tmp_path / "l.sqlite")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "dry run summary" in out and "2 stamped" in out and "pose error" in out
    report = json.loads(path.read_text())
    for key in ("parts", "stamped", "rejected", "missed", "pick_success_rate", "cycle_time_s",
                "pose_error_mm", "pose_error_deg", "perception_ms", "per_part"):
        assert key in report
    for key in ("cycle_time_s", "pose_error_mm", "pose_error_deg", "perception_ms"):
        assert set(report[key]) == {"median", "p95", "max"}
    assert len(report["per_part"]) == 2 and report["per_part"][0]["status"] == "stamped"


def test_cli_dry_run_bad_input_exits_2(tmp_path, capsys):
    assert main(["dry-run", str(tmp_path / "missing.yaml")]) == 2
    assert main(["dry-run", str(DEMO), "--parts", "0"]) == 2
    bad = tmp_path / "faults.yaml"
    bad.write_text("- {device: robot, fault: explode}\n")
    assert main(["dry-run", str(DEMO), "--parts", "1", "--faults", str(bad), "--db", str(tmp_path / "l.sqlite")]) == 2
    err = capsys.readouterr().err
    assert "explode" in err and "Traceback" not in err


def test_a_cell_with_the_second_process_runs_and_stops_it(tmp_path):
    from cellrig import demo_config

    config = demo_config()
    config = config.model_copy(update={"perception": config.perception.model_copy(update={"second_process": True})})
    run = make_run(tmp_path, parts=3, seed=5, wires=False, config=config)
    worker = run.vision.ahead
    assert worker is not None and worker.alive
    report = run_to_end(run)  # (closes the run)
    assert report["final_state"] == "Complete", report["final_cause"]
    assert report["stamped"] == 3 and report["accounted"]
    assert not worker.alive  # the run's end stops the second process
