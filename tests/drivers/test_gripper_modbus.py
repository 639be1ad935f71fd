"""The Modbus grippers against a real protocol peer: a pymodbus TCP server on loopback whose register
callback simulates an AG-95 or a 2F-85 (fingers moving toward the target, stopping on an object)."""

from __future__ import annotations

import socket
import sys
import threading
import time

import pytest

from cell.core.errors import ConfigError, DeviceError, DeviceNotConnectedError
from drivers import registry
from drivers.gripper_modbus import (
    Ag95Config,
    Ag95Gripper,
    GripperMoveResult,
    RobotiqConfig,
)
from tests.drivers.modbus_peers import (
    MODELS,
    tcp_config,
)
from tests.drivers.modbus_peers import rig as peer_rig


@pytest.fixture(params=sorted(MODELS))
def rig(request):
    with peer_rig(request.param) as r:
        yield r


@pytest.fixture
def ag95():
    with peer_rig("ag95") as r:
        yield r


@pytest.fixture
def robotiq():
    with peer_rig("robotiq") as r:
        yield r


def wait_until_stopped(gripper, timeout_s: float = 2.0):
    deadline = time.monotonic() + timeout_s
    while (state := gripper.state()).moving:
        assert time.monotonic() < deadline, "simulated fingers never stopped"
        time.sleep(0.005)
    return state


# -------------------------------------------------------------------------------- shared behaviour


def test_connect_activates_an_inactive_gripper(rig):
    """connect() runs the activation once and leaves the gripper healthy and fully open."""
    rig.gripper.connect()
    state = rig.gripper.state()
    assert rig.sim.activations == 1
    assert state.fault == ""
    assert state.width_m == pytest.approx(rig.stroke_m, abs=1e-3)
    assert not state.holding and not state.moving


def test_connect_leaves_an_active_gripper_holding_its_object(rig):
    """An already active gripper is not re-activated, so an object held from before is not dropped."""
    rig.sim.preset_active(width_m=0.03, holding=True)
    rig.gripper.connect()
    assert rig.sim.activations == 0
    state = rig.gripper.state()
    assert state.holding
    assert state.width_m == pytest.approx(0.03, abs=1e-3)


def test_open_reaches_the_requested_width(rig):
    """open(width) blocks until the fingers stop at that width and reports what was commanded."""
    rig.gripper.connect()
    rig.gripper.close()
    result = rig.gripper.open(0.05)
    assert isinstance(result, GripperMoveResult)
    assert result.width_m == pytest.approx(0.05, abs=1e-3)
    assert result.target_width_m == pytest.approx(0.05, abs=1e-3)
    assert not result.holding and not result.moving and result.fault == ""
    assert rig.gripper.open().width_m == pytest.approx(rig.stroke_m, abs=1e-3)


def test_close_on_nothing_ends_closed_and_not_holding(rig):
    """Closing on empty air ends at zero width without claiming an object."""
    rig.gripper.connect()
    result = rig.gripper.close(force_frac=0.5)
    assert result.width_m == pytest.approx(0.0, abs=1e-3)
    assert not result.holding
    assert not rig.gripper.state().holding


def test_close_on_an_object_reports_holding_at_its_width(rig):
    """Fingers blocked by an object stop at its width and report holding, until opened again."""
    rig.gripper.connect()
    rig.sim.obstacle_width_m = 0.04
    result = rig.gripper.close(force_frac=0.6)
    assert result.holding
    assert result.width_m == pytest.approx(0.04, abs=1e-3)
    assert rig.gripper.state().holding
    released = rig.gripper.open()
    assert not released.holding
    assert released.width_m == pytest.approx(rig.stroke_m, abs=1e-3)


def test_closing_again_on_a_held_object_still_holds(rig):
    """A second close() on an object already gripped returns promptly and still reports holding."""
    rig.gripper.connect()
    rig.sim.obstacle_width_m = 0.04
    rig.gripper.close()
    again = rig.gripper.close(force_frac=0.8)
    assert again.holding
    assert again.width_m == pytest.approx(0.04, abs=1e-3)


def test_out_of_range_commands_are_clamped_and_reported(rig):
    """Widths beyond the stroke and forces beyond the device range are clamped; the result says so."""
    rig.gripper.connect()
    assert rig.gripper.open(0.5).target_width_m == pytest.approx(rig.stroke_m)
    assert rig.gripper.open(-0.2).target_width_m == pytest.approx(0.0)
    strong = rig.gripper.close(force_frac=3.0)
    assert strong.force_frac == pytest.approx(1.0)
    assert strong.speed_frac == pytest.approx(1.0)
    weak = rig.gripper.close(force_frac=0.0)
    expected_min = 0.20 if rig.model == "ag95" else 1 / 255
    assert weak.force_frac == pytest.approx(expected_min)


def test_non_finite_width_is_refused_before_anything_is_written(rig):
    """open(nan) raises DeviceError and sends nothing to the gripper."""
    rig.gripper.connect()
    writes_before = len(rig.sim.writes)
    with pytest.raises(DeviceError, match="nan"):
        rig.gripper.open(float("nan"))
    assert len(rig.sim.writes) == writes_before


def test_fingers_that_never_stop_time_out(rig):
    """A move whose fingers keep reporting motion raises DeviceError after timeout_s."""
    rig.gripper.connect()
    rig.sim.stalled = True
    with pytest.raises(DeviceError, match=r"did not stop within 0\.10 s"):
        rig.gripper.close(timeout_s=0.1)


def test_unanswered_request_raises_device_error_naming_register_and_slave(rig):
    """A peer that stops answering turns into DeviceError naming the register and the slave id."""
    rig.gripper.connect()
    rig.sim.mute = True
    register = "0x0200" if rig.model == "ag95" else "0x07D0"
    with pytest.raises(DeviceError, match=rf"slave {rig.sim.slave_id} .*{register}"):
        rig.gripper.state()


def test_modbus_exception_names_register_slave_and_code(rig):
    """A Modbus exception reply becomes DeviceError with the register, the slave and the code."""
    rig.gripper.connect()
    rig.sim.refuse = True
    with pytest.raises(DeviceError, match=r"slave \d+ .*0x0[27]\w\w.*exception 4 \(device failure\)"):
        rig.gripper.close()


def test_calls_before_connect_raise_not_connected(rig):
    """Every verb on a gripper that was never connected raises DeviceNotConnectedError."""
    g = rig.gripper
    for call in (g.state, g.open, g.close, g.activate):
        with pytest.raises(DeviceNotConnectedError, match=r"call connect\(\) first"):
            call()
    assert rig.sim.writes == []


def test_context_manager_connects_and_disconnects(rig):
    """`with gripper:` connects, and afterwards calls raise DeviceNotConnectedError again."""
    with rig.gripper as g:
        assert g.is_connected
        assert g.state().fault == ""
    assert not rig.gripper.is_connected
    with pytest.raises(DeviceNotConnectedError):
        rig.gripper.state()
    rig.gripper.disconnect()  # idempotent


# ------------------------------------------------------------------------------------ AG-95 specifics


def test_ag95_writes_force_speed_then_position(ag95):
    """A close() sends force %, speed % and finally the position per mille, one register each."""
    ag95.gripper.connect()
    del ag95.sim.writes[:]
    ag95.gripper.close(force_frac=0.37)
    assert ag95.sim.writes == [(0x0101, [37]), (0x0104, [100]), (0x0103, [0])]
    assert ag95.sim.force_pct == 37


def test_ag95_activation_writes_full_init(ag95):
    """Activation writes 0xA5 to the init register and waits for init state 1."""
    ag95.gripper.connect()
    assert (0x0100, [0xA5]) in ag95.sim.writes
    assert ag95.sim.init_state == 1


def test_ag95_lost_initialisation_is_a_fault_that_blocks_motion(ag95):
    """A gripper that lost its initialisation reports a fault and refuses to move until activate()."""
    ag95.gripper.connect()
    ag95.sim.lose_init()
    assert ag95.gripper.state().fault == "not activated"
    with pytest.raises(DeviceError, match="call activate"):
        ag95.gripper.close()
    ag95.gripper.activate()
    assert ag95.gripper.state().fault == ""
    assert ag95.gripper.close().width_m == pytest.approx(0.0, abs=1e-3)


def test_ag95_dropped_object_is_no_longer_held(ag95):
    """After the grip state says 'object dropped', the gripper no longer reports holding."""
    ag95.gripper.connect()
    ag95.sim.obstacle_width_m = 0.03
    assert ag95.gripper.close().holding
    ag95.sim.drop()
    state = wait_until_stopped(ag95.gripper)
    assert not state.holding
    assert state.width_m == pytest.approx(0.0, abs=1e-3)


# ---------------------------------------------------------------------------------- 2F-85 specifics


def test_robotiq_activation_and_close_match_the_manual_frames(robotiq):
    """Activation resets then sets rACT; a full-speed full-force close packs 0x0900, 0x00FF, 0xFFFF."""
    robotiq.gripper.connect()
    assert robotiq.sim.writes[:2] == [(0x03E8, [0x0000, 0x0000, 0x0000]), (0x03E8, [0x0100, 0x0000, 0x0000])]
    del robotiq.sim.writes[:]
    robotiq.gripper.close(force_frac=1.0)
    assert robotiq.sim.writes == [(0x03E8, [0x0900, 0x00FF, 0xFFFF])]


def test_robotiq_fault_is_reported_blocks_motion_and_clears_on_activate(robotiq):
    """A gFLT fault shows in state(), makes close() raise, and is cleared by re-activation."""
    robotiq.gripper.connect()
    robotiq.sim.fault = 0x08
    state = robotiq.gripper.state()
    assert "0x08" in state.fault and "temperature" in state.fault
    with pytest.raises(DeviceError, match="0x08"):
        robotiq.gripper.close()
    robotiq.gripper.activate()
    assert robotiq.gripper.state().fault == ""
    assert robotiq.sim.activations == 2


def test_robotiq_fault_during_motion_raises(robotiq):
    """A fault raised while the fingers move ends the blocking call with DeviceError."""
    robotiq.gripper.connect()
    robotiq.gripper.close()
    robotiq.sim.stalled = True
    timer = threading.Timer(0.05, lambda: setattr(robotiq.sim, "fault", 0x0E))
    timer.start()
    try:
        with pytest.raises(DeviceError, match="fault during motion: gFLT 0x0E"):
            robotiq.gripper.open(timeout_s=1.0)
    finally:
        timer.cancel()


def test_robotiq_activation_fault_fails_connect_and_leaves_it_disconnected(robotiq):
    """An activation fault makes connect() raise DeviceError and the driver stays disconnected."""
    robotiq.sim.activation_fault = True
    with pytest.raises(DeviceError, match="activation failed: gFLT 0x0D"):
        robotiq.gripper.connect()
    assert not robotiq.gripper.is_connected


# -------------------------------------------------------------------------------- config and wiring


def test_config_defaults_follow_the_datasheets():
    """Defaults: AG-95 slave 1 / 95 mm, 2F-85 slave 9 / 85 mm, both RTU at 115200."""
    ag, rq = Ag95Config(), RobotiqConfig()
    assert (ag.slave_id, ag.stroke_m, ag.transport, ag.baudrate) == (1, 0.095, "rtu", 115200)
    assert (rq.slave_id, rq.stroke_m, rq.transport, rq.baudrate) == (9, 0.085, "rtu", 115200)


def test_config_rejects_out_of_range_values_and_unknown_transport():
    """Out-of-range numbers and an unknown transport raise ConfigError naming the key."""
    with pytest.raises(ConfigError, match=r"gripper\.speed_frac = 1\.5"):
        Ag95Config(speed_frac=1.5)
    with pytest.raises(ConfigError, match=r"gripper\.transport = 'usb' is not one of 'rtu', 'tcp'"):
        RobotiqConfig(transport="usb")


def test_registry_builds_both_types_without_io():
    """The registry builds either gripper from its config; nothing connects yet."""
    assert registry.get("gripper", "robotiq").config_cls is RobotiqConfig
    g = registry.build("gripper", "ag95", Ag95Config(serial_port="/dev/does-not-exist"))
    assert isinstance(g, Ag95Gripper) and not g.is_connected


@pytest.mark.parametrize("model", sorted(MODELS))
def test_rtu_without_serial_port_names_the_config_key(model):
    """An RTU gripper with no serial port configured says which key to set."""
    _, gripper_cls, config_cls = MODELS[model]
    with pytest.raises(DeviceError, match=r"gripper\.serial_port is empty"):
        gripper_cls(config_cls()).connect()


def test_tcp_without_host_names_the_config_key():
    """A TCP gripper with no host configured says which key to set."""
    with pytest.raises(DeviceError, match=r"gripper\.host is empty"):
        Ag95Gripper(Ag95Config(transport="tcp")).connect()


def test_rtu_without_pyserial_says_how_to_install_it(monkeypatch):
    """Without pyserial, an RTU connect explains the install command."""
    monkeypatch.setitem(sys.modules, "serial", None)
    with pytest.raises(DeviceError, match=r"pip install 'pymodbus\[serial\]'"):
        Ag95Gripper(Ag95Config(serial_port="/dev/ttyUSB0")).connect()


def test_unreachable_peer_raises_device_error():
    """Connecting to a port where nothing listens raises DeviceError naming the address."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    gripper = Ag95Gripper(tcp_config(Ag95Config, port))
    with pytest.raises(DeviceError, match=rf"cannot open 127\.0\.0\.1:{port}"):
        gripper.connect()
    assert not gripper.is_connected
