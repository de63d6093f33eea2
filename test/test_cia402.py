"""CiA 402 power state machine: statusword/controlword bit patterns, transitions, faults.

The expected values below are written from the standard's tables (IEC 61800-7-201,
statusword 0x6041 and controlword 0x6040), not derived from the module's own tables.
"""
import itertools

import pytest

from ulel_sim.hardware import cia402
from ulel_sim.hardware.cia402 import (CONTROLWORD, Command, DriveStateMachine, State,
                                      decode_controlword, decode_statusword,
                                      describe_fault, encode_statusword, error_register,
                                      next_command)

S = State

# statusword -> state, with don't-care bits (4, 5 where free, 7..15) set in some rows
STATUSWORDS = [
    (0x0000, S.NOT_READY_TO_SWITCH_ON),
    (0x0010, S.NOT_READY_TO_SWITCH_ON),
    (0x0020, S.NOT_READY_TO_SWITCH_ON),
    (0xFFB0, S.NOT_READY_TO_SWITCH_ON),
    (0x0040, S.SWITCH_ON_DISABLED),
    (0x0250, S.SWITCH_ON_DISABLED),
    (0x0270, S.SWITCH_ON_DISABLED),
    (0xFFF0, S.SWITCH_ON_DISABLED),
    (0x0021, S.READY_TO_SWITCH_ON),
    (0x0231, S.READY_TO_SWITCH_ON),
    (0xFFB1, S.READY_TO_SWITCH_ON),
    (0x0023, S.SWITCHED_ON),
    (0x0233, S.SWITCHED_ON),
    (0x0027, S.OPERATION_ENABLED),
    (0x0237, S.OPERATION_ENABLED),
    (0x1637, S.OPERATION_ENABLED),   # + remote, target reached, follows command value
    (0x0007, S.QUICK_STOP_ACTIVE),
    (0x0217, S.QUICK_STOP_ACTIVE),
    (0x000F, S.FAULT_REACTION_ACTIVE),
    (0x003F, S.FAULT_REACTION_ACTIVE),
    (0x0008, S.FAULT),
    (0x0218, S.FAULT),
    (0x0238, S.FAULT),
    (0x0001, S.UNKNOWN),             # ready to switch on without bit 5
    (0x0041, S.UNKNOWN),             # switch on disabled with bit 0
    (0x0003, S.UNKNOWN),
    (0x0067, S.UNKNOWN),             # operation enabled with switch on disabled
]


@pytest.mark.parametrize('sw,state', STATUSWORDS, ids=[f'0x{s:04X}' for s, _ in STATUSWORDS])
def test_decode_statusword_bit_patterns(sw, state):
    assert decode_statusword(sw) is state


@pytest.mark.parametrize('state', [s for s in State if s is not S.UNKNOWN])
def test_encode_decode_round_trip_with_every_flag(state):
    names = ('voltage', 'warning', 'remote', 'target_reached', 'internal_limit', 'follows')
    for combo in itertools.product((False, True), repeat=len(names)):
        sw = encode_statusword(state, **dict(zip(names, combo)))
        assert decode_statusword(sw) is state
        assert 0 <= sw <= 0xFFFF
    # the standard's bit meanings hold in the encoded word
    sw = encode_statusword(state)
    assert bool(sw & 0x08) == (state in (S.FAULT, S.FAULT_REACTION_ACTIVE))
    assert bool(sw & 0x04) == (state in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE,
                                         S.FAULT_REACTION_ACTIVE))
    assert bool(sw & 0x40) == (state is S.SWITCH_ON_DISABLED)


def test_encode_refuses_unknown():
    with pytest.raises(ValueError):
        encode_statusword(S.UNKNOWN)


CONTROLWORDS = [
    (0x0006, Command.SHUTDOWN), (0x000E, Command.SHUTDOWN), (0x0086, Command.SHUTDOWN),
    (0x0007, Command.SWITCH_ON), (0x0107, Command.SWITCH_ON),
    (0x000F, Command.ENABLE_OPERATION), (0x008F, Command.ENABLE_OPERATION),
    (0x0000, Command.DISABLE_VOLTAGE), (0x0001, Command.DISABLE_VOLTAGE),
    (0x0004, Command.DISABLE_VOLTAGE), (0x000D, Command.DISABLE_VOLTAGE),
    (0x0080, Command.DISABLE_VOLTAGE),
    (0x0002, Command.QUICK_STOP), (0x0003, Command.QUICK_STOP),
    (0x000A, Command.QUICK_STOP), (0x000B, Command.QUICK_STOP),
]


@pytest.mark.parametrize('cw,cmd', CONTROLWORDS, ids=[f'0x{c:04X}' for c, _ in CONTROLWORDS])
def test_decode_controlword(cw, cmd):
    assert decode_controlword(cw) is cmd


def test_controlword_constants_are_the_standard_words():
    assert CONTROLWORD == {Command.SHUTDOWN: 0x06, Command.SWITCH_ON: 0x07,
                           Command.ENABLE_OPERATION: 0x0F, Command.DISABLE_VOLTAGE: 0x00,
                           Command.QUICK_STOP: 0x02, Command.FAULT_RESET: 0x80}
    for cmd, cw in CONTROLWORD.items():
        if cmd is not Command.FAULT_RESET:
            assert decode_controlword(cw) is cmd


# ------------------------------------------------------------------ drive state machine

def machine_in(state, quick_stop_option=2):
    """A DriveStateMachine brought to ``state`` by the standard's own path."""
    sm = DriveStateMachine(quick_stop_option)
    if state is S.NOT_READY_TO_SWITCH_ON:
        return sm
    sm.step()                                     # 1
    path = {S.SWITCH_ON_DISABLED: [], S.READY_TO_SWITCH_ON: [0x06],
            S.SWITCHED_ON: [0x06, 0x07], S.OPERATION_ENABLED: [0x06, 0x07, 0x0F],
            S.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02]}
    if state in path:
        for cw in path[state]:
            sm.on_controlword(cw)
    elif state is S.FAULT_REACTION_ACTIVE:
        sm.fault(0x2310)
    elif state is S.FAULT:
        sm.fault(0x2310)
        sm.step()
    assert sm.state is state
    return sm


SD, RS, SO, OE, QS = S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, \
    S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE
# (state, controlword) -> (next state, transitions taken): the standard's diagram
TRANSITION_TABLE = [
    (SD, 0x06, RS, [2]), (SD, 0x07, SD, []), (SD, 0x0F, SD, []), (SD, 0x00, SD, []),
    (SD, 0x02, SD, []),
    (RS, 0x06, RS, []), (RS, 0x07, SO, [3]), (RS, 0x0F, OE, [3, 4]), (RS, 0x00, SD, [7]),
    (RS, 0x02, SD, [7]),
    (SO, 0x06, RS, [6]), (SO, 0x07, SO, []), (SO, 0x0F, OE, [4]), (SO, 0x00, SD, [10]),
    (SO, 0x02, SD, [10]),
    (OE, 0x06, RS, [8]), (OE, 0x07, SO, [5]), (OE, 0x0F, OE, []), (OE, 0x00, SD, [9]),
    (OE, 0x02, QS, [11]),
    (QS, 0x06, QS, []), (QS, 0x07, QS, []), (QS, 0x0F, QS, []),   # 16 not with option 2
    (QS, 0x00, SD, [12]), (QS, 0x02, QS, []),
]


@pytest.mark.parametrize('state,cw,expect,numbers', TRANSITION_TABLE,
                         ids=[f'{s.name}-0x{c:02X}' for s, c, _, _ in TRANSITION_TABLE])
def test_transitions(state, cw, expect, numbers):
    sm = machine_in(state)
    before = list(sm.history)
    assert sm.on_controlword(cw) is expect
    assert sm.history[len(before):] == numbers
    assert sm.torque_enabled == (expect is OE)


def test_module_table_matches_the_standard():
    # every command-driven change of TRANSITION_TABLE is in cia402.TRANSITIONS and back
    seen = {(s, decode_controlword(cw)): (e, tuple(n))
            for s, cw, e, n in TRANSITION_TABLE if n}
    seen[(QS, Command.ENABLE_OPERATION)] = (OE, (16,))      # option-dependent
    assert seen == cia402.TRANSITIONS


def test_quick_stop_option_6_stays_and_returns_with_16():
    sm = machine_in(QS, quick_stop_option=6)
    sm.step()
    assert sm.state is QS                                  # stays in quick stop active
    assert sm.on_controlword(0x0F) is OE
    assert sm.history[-1] == 16


def test_quick_stop_option_2_falls_to_switch_on_disabled():
    sm = machine_in(QS)
    assert not sm.torque_enabled
    assert sm.step() is SD
    assert sm.history[-1] == 12


def test_power_on_path():
    sm = DriveStateMachine()
    assert sm.state is S.NOT_READY_TO_SWITCH_ON
    assert sm.on_controlword(0x06) is S.NOT_READY_TO_SWITCH_ON     # not yet
    assert sm.step() is SD
    assert sm.history == [0, 1]


@pytest.mark.parametrize('state', [SD, RS, SO, OE, QS])
def test_fault_from_any_state_then_reset(state):
    sm = machine_in(state)
    sm.fault(0x2310)
    assert sm.state is S.FAULT_REACTION_ACTIVE and sm.history[-1] == 13
    assert not sm.torque_enabled
    assert sm.statusword() & 0x08
    # commands are ignored during the reaction and in fault, except a reset edge
    for cw in (0x06, 0x07, 0x0F, 0x02, 0x00):
        assert sm.on_controlword(cw) is S.FAULT_REACTION_ACTIVE
    assert sm.step() is S.FAULT and sm.history[-1] == 14
    assert sm.fault_code == 0x2310
    for cw in (0x06, 0x07, 0x0F, 0x02, 0x00):
        assert sm.on_controlword(cw) is S.FAULT
    assert sm.on_controlword(0x80) is SD and sm.history[-1] == 15
    assert sm.fault_code == 0
    assert decode_statusword(sm.statusword()) is SD


def test_fault_reset_needs_a_rising_edge():
    sm = machine_in(OE)
    sm.last_controlword = 0x80            # bit 7 already high when the fault comes
    sm.fault(0x8611)
    sm.step()
    assert sm.on_controlword(0x80) is S.FAULT       # no edge: 1 -> 1
    assert sm.on_controlword(0x00) is S.FAULT
    assert sm.on_controlword(0x80) is SD            # 0 -> 1


def test_persistent_fault_refuses_reset_until_cause_cleared():
    sm = machine_in(OE)
    sm.fault(0x4210, persistent=True)
    sm.step()
    for _ in range(3):
        sm.on_controlword(0x80)
        assert sm.state is S.FAULT
        sm.on_controlword(0x00)
    sm.clear_fault_cause()
    assert sm.on_controlword(0x80) is SD


def test_second_fault_keeps_the_first_code():
    sm = machine_in(OE)
    sm.fault(0x2310)
    sm.fault(0x3210)
    sm.step()
    sm.fault(0x4210)
    assert sm.state is S.FAULT and sm.fault_code == 0x2310


def test_bad_quick_stop_option_is_refused():
    with pytest.raises(ValueError, match='quick_stop_option'):
        DriveStateMachine(quick_stop_option=3)


# ------------------------------------------------------------------ master side

@pytest.mark.parametrize('state', [SD, RS, SO, OE, QS, S.FAULT, S.FAULT_REACTION_ACTIVE,
                                   S.NOT_READY_TO_SWITCH_ON])
def test_next_command_walks_any_state_to_operation_enabled(state):
    sm = machine_in(state)
    prev = 0x02
    for n in range(10):
        if sm.state is OE:
            break
        cw = next_command(decode_statusword(sm.statusword()), prev)
        if cw is None:
            sm.step()                     # automatic transition pending
        else:
            sm.on_controlword(cw)
            prev = cw
    assert sm.state is OE, sm.history
    assert n <= 6


def test_next_command_in_fault():
    assert next_command(S.FAULT, 0x02) == 0x80
    assert next_command(S.FAULT, 0x80) == 0x00          # falling edge before retrying
    assert next_command(S.FAULT, 0x02, allow_fault_reset=False) is None
    assert next_command(S.FAULT_REACTION_ACTIVE) is None
    assert next_command(S.NOT_READY_TO_SWITCH_ON) is None
    assert next_command(S.UNKNOWN) is None
    assert next_command(OE) == 0x0F and next_command(SO) == 0x0F
    assert next_command(RS) == 0x07 and next_command(SD) == 0x06
    assert next_command(QS) == 0x00


def test_fault_texts_and_error_register():
    assert describe_fault(0x2310) == '0x2310 continuous over current'
    assert describe_fault(0x8130) == '0x8130 life guard error or heartbeat error'
    assert describe_fault(0x2399) == '0x2399 current'             # class fallback
    assert describe_fault(0xFF12) == '0xFF12 device specific'
    assert error_register(0) == 0
    assert error_register(0x2310) == 0x03                         # generic + current
    assert error_register(0x3210) == 0x05                         # generic + voltage
    assert error_register(0x4210) == 0x09                         # generic + temperature
    assert error_register(0x8130) == 0x11                         # generic + communication
    assert error_register(0xFF01) == 0x81
