"""Issue 22, part 3: ``canopen``'s own CiA 402 master (``BaseNode402``) as a reference client of the
simulated device, so the device is checked against a master the project did not write: NMT, SDO,
PDO configuration, ``setup_402_state_machine``, ``op_mode``, every state through ``state = ...``
(QUICK STOP ACTIVE and back, a fault, its reaction and the fault reset), and NMT reset with boot-up.

The reference client waits with its own timeouts (raised here: the machine may be loaded); nothing
asserts a latency."""

import time
import uuid

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from coexos_id.control import cia402
from coexos_id.control.profile import DEFAULT_PROFILE, load_profile
from coexos_id.control.sim.service import build_sim_device
from coexos_id.control.sim.vbus import QuickVirtualBus
from coexos_id.experiments import protocol

SYNC_S = 0.002


@pytest.fixture
def reference():
    profile = load_profile(DEFAULT_PROFILE, real_bus=False)
    channel = f"ref402-{uuid.uuid4().hex[:8]}"
    device = build_sim_device(profile, QuickVirtualBus(channel), None, protocol.experiment("IV"), plant="light",
                              sync_time=True)
    device.start()
    net = canopen.Network(QuickVirtualBus(channel))
    net.connect()
    nodes = []
    for j in profile.joints:
        node = BaseNode402(j.node_id, str(profile.drive_eds))
        for name in ("TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_CHECK_TPDO",
                     "TIMEOUT_SWITCH_OP_MODE", "TIMEOUT_RESET_FAULT"):
            setattr(node, name, 5.0)
        node.sdo.RESPONSE_TIMEOUT = 5.0
        net.add_node(node)
        nodes.append(node)
    try:
        yield device, net, nodes
    finally:
        try:
            net.sync.stop()
        except Exception:
            pass
        net.disconnect()
        device.stop()


def _configure(node):
    """PDOs as a generic CiA 402 master would map them: TPDO1 statusword (SYNC), RPDO1 controlword
    + target torque (event-driven: the client sends it on every controlword change)."""
    node.nmt.state = "PRE-OPERATIONAL"
    node.tpdo.read()
    node.rpdo.read()
    t1 = node.tpdo[1]
    t1.clear()
    t1.add_variable(cia402.STATUSWORD)
    t1.add_variable(cia402.TORQUE_ACTUAL)
    t1.trans_type, t1.enabled = 1, True
    t2 = node.tpdo[2]
    t2.clear()
    t2.add_variable(cia402.POSITION_ACTUAL)
    t2.add_variable(cia402.VELOCITY_ACTUAL)
    t2.trans_type, t2.enabled = 1, True
    r1 = node.rpdo[1]
    r1.clear()
    r1.add_variable(cia402.CONTROLWORD)
    r1.add_variable(cia402.TARGET_TORQUE)
    r1.trans_type, r1.enabled = 255, True
    for m in (t1, t2, r1):
        m.save()
    node.sdo[cia402.QUICK_STOP_OPTION].raw = 6         # stay in QUICK STOP ACTIVE: transition 16 is allowed
    node.setup_402_state_machine(read_pdos=False)


def test_reference_master_walks_every_state_of_the_simulated_drives(reference):
    """Old device: ``state = 'QUICK STOP ACTIVE'`` timed out on all five drives (the state lasted
    zero cycles); FAULT REACTION ACTIVE was skipped; 0x603F read 0 during the fault."""
    device, net, nodes = reference
    for node in nodes:
        _configure(node)
    net.nmt.state = "OPERATIONAL"
    net.sync.start(SYNC_S)
    for node in nodes:
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
    seen = {n.id: [] for n in nodes}
    for node in nodes:
        for target in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE",
                       "OPERATION ENABLED", "QUICK STOP ACTIVE", "SWITCH ON DISABLED", "OPERATION ENABLED"):
            node.state = target
            seen[node.id].append(node.state)
    for node in nodes:
        assert seen[node.id][-1] == "OPERATION ENABLED" and "QUICK STOP ACTIVE" in seen[node.id]
    # a fault of the drive: FAULT REACTION ACTIVE (its ramp) -> FAULT, with the error objects filled
    d = device.drives[2]
    d.fault(0x2310)
    node = nodes[2]
    states = set()
    for _ in range(400):                             # SYNC-driven: bounded by TPDOs received
        node.check_statusword()
        states.add(node.state)
        if node.state == "FAULT":
            break
    assert {"FAULT REACTION ACTIVE", "FAULT"} <= states and node.is_faulted()
    assert node.sdo[cia402.ERROR_CODE].raw == 0x2310 and node.sdo[cia402.ERROR_REGISTER].raw & 0x01
    node.reset_from_fault()
    assert node.state == "OPERATION ENABLED" and not node.is_faulted()
    assert node.sdo[cia402.ERROR_CODE].raw == 0
    assert device.errors == []


def test_reference_master_nmt_reset_gives_boot_up_and_defaults(reference):
    """Old device: RESET NODE reset nothing (still enabled, 0x1017 kept) and sent no boot-up."""
    device, net, nodes = reference
    node = nodes[0]
    _configure(node)
    node.sdo[cia402.PRODUCER_HEARTBEAT].raw = 20
    node.nmt.state = "OPERATIONAL"
    net.sync.start(SYNC_S)
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    heard = []
    node.nmt.add_heartbeat_callback(heard.append)
    node.nmt.state = "RESET"
    for _ in range(500):                             # bounded by polls (the boot-up may come at once)
        if 0 in heard:
            break
        time.sleep(0.01)
    assert 0 in heard, "no boot-up frame (0x700 + id, data 0x00) after NMT RESET NODE"
    assert device.drives[0].state == cia402.SWITCH_ON_DISABLED and device.drives[0].mode == 0
    assert node.sdo[cia402.PRODUCER_HEARTBEAT].raw == node.object_dictionary[cia402.PRODUCER_HEARTBEAT].default
    assert node.sdo[cia402.STATUSWORD].raw & 0x6F == cia402.STATUSWORD_OF[cia402.SWITCH_ON_DISABLED]
