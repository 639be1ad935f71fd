"""`cell run` on the real-cell code path against real protocol peers: the loopback AUBO JSON-RPC
controller, a Modbus AG-95 peer and recorded camera frames. Operator prompts and `--yes`."""

from __future__ import annotations

import io
import shutil
import sys

import numpy as np
import pytest
import yaml

from cell.cli import main
from cell.config import load_config, shipped_config_path
from drivers.aubo_fake import FakeAuboController
from drivers.base import Frame
from drivers.replay import save_frame
from tests.drivers.modbus_peers import Ag95Sim, LoopbackServer

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two frames of a cup on the simulated table, recorded as a replay camera reads them."""
    from cell.wiring import build_sim_world
    from drivers.sim import Scene

    cfg = load_config(shipped_config_path("sim.yaml"))
    world = build_sim_world(cfg)
    folder = tmp_path_factory.mktemp("frames")
    try:
        world.reset(Scene.single("cup", 0.45, 0.0, yaw_rad=0.3))
        K = world.intrinsics(640, 480)
        r = world.render(640, 480, rgb=True, depth=True)
        for i in range(2):
            save_frame(folder / f"frame-{i:04d}.npz", Frame(r.rgb, r.depth_m.astype(np.float32), K, float(i)))
    finally:
        world.close()
    return folder


@pytest.fixture
def real_cell(tmp_path, frames, monkeypatch):
    """A real-cell config pointing at the peers, with a calibration file beside it."""
    monkeypatch.setenv("CELL_AUBO_PASSWORD", "secret")
    home = np.radians([-30.0, 20.0, 90.0, -20.0, 90.0, 0.0])
    with FakeAuboController(q0_rad=home) as aubo, LoopbackServer(Ag95Sim()) as gripper:
        data = yaml.safe_load(shipped_config_path("aubo-real.yaml").read_text())
        data["devices"]["arm"].update(host="127.0.0.1", port=aubo.port, call_timeout_s=2.0, poll_period_s=0.002)
        data["devices"]["gripper"] = {"type": "ag95", "transport": "tcp", "host": "127.0.0.1", "port": gripper.port,
                                      "timeout_s": 0.3, "poll_period_s": 0.005, "speed_frac": 1.0}
        data["devices"]["camera"] = {"type": "replay", "folder": str(frames)}
        data["robot"]["speed_scale"] = 1.0
        data["paths"]["calibration_file"] = "calibration.yaml"
        data["paths"]["logs_dir"] = str(tmp_path / "logs")
        shutil.copy(shipped_config_path("sim-calibration.yaml"), tmp_path / "calibration.yaml")
        path = tmp_path / "cell.yaml"
        path.write_text(yaml.safe_dump(data))
        yield path, aubo


def test_motion_waits_for_the_operators_confirmation(real_cell, monkeypatch, capsys):
    """Without --yes the run asks before any motion; answering no starts nothing."""
    path, aubo = real_cell
    monkeypatch.setattr(sys, "stdin", io.StringIO("n\n"))
    rc = main(["run", "--config", str(path), "--target", "cup", "--trials", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and "start 1 trials of cup on the real cell?" in err and "not started" in err
    assert aubo.received_servo_points == [] and not any("moveJoint" in e.request.get("method", "")
                                                        for e in aubo.exchanges)


def test_prompts_without_an_answer_stop_cleanly(real_cell, monkeypatch, capsys):
    """Closed standard input at a prompt is one clear line, not a hang or a traceback."""
    path, _ = real_cell
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    rc = main(["run", "--config", str(path), "--target", "cup", "--trials", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and "--yes" in err and "Traceback" not in err


def test_yes_runs_a_trial_on_the_loopback_cell_and_records_it(real_cell, monkeypatch, capsys):
    """With --yes and the placement prompt answered, the trial drives the loopback controller and the
    Modbus gripper from recorded frames, and its recording holds the outcome."""
    path, aubo = real_cell
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n"))
    rc = main(["run", "--config", str(path), "--target", "cup", "--trials", "1", "--yes", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert '"trials": 1' in out
    assert "place or shuffle the objects" in err
    assert len(aubo.received_servo_points) > 10  # the approach was streamed to the controller
    (rrd,) = (path.parent / "logs").glob("run-*/trial-001.rrd")
    import rerun as rr

    outcome = None
    for chunk in rr.chunk.RrdReader(str(rrd)).store().stream():
        if chunk.entity_path == "/trial/outcome":
            b = chunk.to_record_batch()
            outcome = {n: b.column(n).to_pylist()[0][0] for n in ("detected_known", "reason", "target")}
    assert outcome is not None and outcome["target"] == "cup"
    assert outcome["detected_known"] is False  # a real cell without --label knows nothing of detection
    # The gripper peer holds nothing, so the trial ends as a miss at the earliest.
    assert outcome["reason"] in ("grasp_missed", "none", "collision", "lift_failed")
