"""CiA 402 (IEC 61800-7-201) power drive state machine, without any I/O.

Both ends of the link use this module: the bridge decodes the statusword (0x6041) of each
drive and picks the controlword (0x6040) that walks it towards *Operation enabled*; the
virtual drive runs :class:`DriveStateMachine` on the controlwords it receives.

Statusword state patterns (bit 0 ready to switch on, 1 switched on, 2 operation enabled,
3 fault, 4 voltage enabled, 5 quick stop (active low), 6 switch on disabled)::

    state                    mask   value   bits 6..0
    NOT_READY_TO_SWITCH_ON   0x4F   0x00    0 x x 0 0 0 0
    SWITCH_ON_DISABLED       0x4F   0x40    1 x x 0 0 0 0
    READY_TO_SWITCH_ON       0x6F   0x21    0 1 x 0 0 0 1
    SWITCHED_ON              0x6F   0x23    0 1 x 0 0 1 1
    OPERATION_ENABLED        0x6F   0x27    0 1 x 0 1 1 1
    QUICK_STOP_ACTIVE        0x6F   0x07    0 0 x 0 1 1 1
    FAULT_REACTION_ACTIVE    0x4F   0x0F    0 x x 1 1 1 1
    FAULT                    0x4F   0x08    0 x x 1 0 0 0

Controlword commands (bit 0 switch on, 1 enable voltage, 2 quick stop (active low),
3 enable operation, 7 fault reset on its rising edge)::

    command             bits 7,3..0    word     transitions
    SHUTDOWN            0 x 1 1 0      0x0006   2, 6, 8
    SWITCH_ON           0 0 1 1 1      0x0007   3, 5 (= "disable operation")
    ENABLE_OPERATION    0 1 1 1 1      0x000F   4, 16; 3+4 from Ready to switch on
    DISABLE_VOLTAGE     0 x x 0 x      0x0000   7, 9, 10, 12
    QUICK_STOP          0 x 0 1 x      0x0002   7, 10, 11
    FAULT_RESET         0->1 x x x x   0x0080   15

Transition numbers are those of the standard's state diagram; :data:`TRANSITIONS` is the
table the drive side executes and the tests check.
"""
from __future__ import annotations

import enum

# ----------------------------------------------------------------------------- states


class State(enum.Enum):
    """Power states of a CiA 402 drive (plus ``UNKNOWN`` for an undecodable word)."""

    NOT_READY_TO_SWITCH_ON = 'not ready to switch on'
    SWITCH_ON_DISABLED = 'switch on disabled'
    READY_TO_SWITCH_ON = 'ready to switch on'
    SWITCHED_ON = 'switched on'
    OPERATION_ENABLED = 'operation enabled'
    QUICK_STOP_ACTIVE = 'quick stop active'
    FAULT_REACTION_ACTIVE = 'fault reaction active'
    FAULT = 'fault'
    UNKNOWN = 'unknown'


#: (mask, value) of the statusword for each state, in decoding order.
STATUSWORD_PATTERNS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}

# statusword bits
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5          # 0 = quick stop active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_DRIVE_FOLLOWS = 1 << 12      # CSx modes: drive follows the command value
STATE_BITS = 0x6F               # the bits that carry the state


def decode_statusword(sw: int) -> State:
    """The power state encoded in statusword ``sw`` (``State.UNKNOWN`` if none matches)."""
    sw = int(sw)
    for state, (mask, value) in STATUSWORD_PATTERNS.items():
        if sw & mask == value:
            return state
    return State.UNKNOWN


#: State bits (of :data:`STATE_BITS`) a drive reports in each state.
_STATE_WORD = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION_ACTIVE: 0x0F,
    State.FAULT: 0x08,
}


def encode_statusword(state: State, *, voltage: bool = True, warning: bool = False,
                      remote: bool = True, target_reached: bool = False,
                      internal_limit: bool = False, follows: bool = False) -> int:
    """Statusword a drive reports in ``state`` with the given flag bits.

    Bit 5 (quick stop, active low) is set in every state except Quick stop active and the
    fault states, where the state pattern fixes it to 0 (as most drives do).
    """
    if state is State.UNKNOWN:
        raise ValueError('cannot encode the UNKNOWN state')
    sw = _STATE_WORD[state]
    if state in (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED):
        sw |= SW_QUICK_STOP
    if voltage and state not in (State.NOT_READY_TO_SWITCH_ON,):
        sw |= SW_VOLTAGE_ENABLED
    if warning:
        sw |= SW_WARNING
    if remote:
        sw |= SW_REMOTE
    if target_reached:
        sw |= SW_TARGET_REACHED
    if internal_limit:
        sw |= SW_INTERNAL_LIMIT
    if follows:
        sw |= SW_DRIVE_FOLLOWS
    return sw


# --------------------------------------------------------------------------- commands


class Command(enum.Enum):
    """Device control commands of the controlword."""

    SHUTDOWN = 'shutdown'
    SWITCH_ON = 'switch on'                 # also "disable operation" from Operation enabled
    ENABLE_OPERATION = 'enable operation'   # also "switch on + enable operation"
    DISABLE_VOLTAGE = 'disable voltage'
    QUICK_STOP = 'quick stop'
    FAULT_RESET = 'fault reset'


#: The controlword the master sends for each command.
CONTROLWORD: dict[Command, int] = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.FAULT_RESET: 0x0080,
}

CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2          # 0 = quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8


def decode_controlword(cw: int) -> Command:
    """The device control command of ``cw``, ignoring the fault-reset bit (an edge).

    Priority follows the standard's table: disable voltage (bit 1 clear) over quick stop
    (bit 2 clear) over shutdown (bit 0 clear) over switch on (bit 3 clear).
    """
    cw = int(cw)
    if not cw & CW_ENABLE_VOLTAGE:
        return Command.DISABLE_VOLTAGE
    if not cw & CW_QUICK_STOP:
        return Command.QUICK_STOP
    if not cw & CW_SWITCH_ON:
        return Command.SHUTDOWN
    if not cw & CW_ENABLE_OPERATION:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


S = State
C = Command
#: Transitions driven by a command: ``(state, command) -> (new state, transition numbers)``
#: (Enable operation from Ready to switch on takes 3 then 4, as the standard allows).
#: Pairs not listed leave the state unchanged. Fault reset (15) needs a rising edge of bit 7
#: and is handled by :class:`DriveStateMachine`; 16 (quick stop -> enabled) is allowed only
#: with quick stop option codes 5..8 (see ``DriveStateMachine.quick_stop_option``).
TRANSITIONS: dict[tuple[State, Command], tuple[State, tuple[int, ...]]] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, (2,)),
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): (S.SWITCHED_ON, (3,)),
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, (3, 4)),
    (S.SWITCHED_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, (4,)),
    (S.OPERATION_ENABLED, C.SWITCH_ON): (S.SWITCHED_ON, (5,)),
    (S.SWITCHED_ON, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, (6,)),
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, (7,)),
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, (7,)),
    (S.OPERATION_ENABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, (8,)),
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, (9,)),
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, (10,)),
    (S.SWITCHED_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, (10,)),
    (S.OPERATION_ENABLED, C.QUICK_STOP): (S.QUICK_STOP_ACTIVE, (11,)),
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, (12,)),
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, (16,)),
}
del S, C

#: States in which the power stage is on and a torque can be produced.
TORQUE_STATES = frozenset({State.OPERATION_ENABLED})
#: States a fault leads to (the drive produces no torque once in FAULT).
FAULT_STATES = frozenset({State.FAULT_REACTION_ACTIVE, State.FAULT})


# ------------------------------------------------------------------------ master side

def next_command(state: State, previous_controlword: int = 0,
                 allow_fault_reset: bool = True) -> int | None:
    """Controlword that moves a drive from ``state`` one step towards Operation enabled.

    ``previous_controlword`` is the word last sent: a fault reset needs a rising edge of
    bit 7, so after an unanswered 0x0080 this returns 0x0000 first. Returns ``None`` when
    the drive must be left alone (its automatic transitions: Not ready to switch on, Fault
    reaction active; or Fault when ``allow_fault_reset`` is false).
    """
    if state is State.OPERATION_ENABLED:
        return CONTROLWORD[Command.ENABLE_OPERATION]
    if state is State.SWITCHED_ON:
        return CONTROLWORD[Command.ENABLE_OPERATION]
    if state is State.READY_TO_SWITCH_ON:
        return CONTROLWORD[Command.SWITCH_ON]
    if state is State.SWITCH_ON_DISABLED:
        return CONTROLWORD[Command.SHUTDOWN]
    if state is State.QUICK_STOP_ACTIVE:
        # go round through Switch on disabled: transition 16 is optional in drives
        return CONTROLWORD[Command.DISABLE_VOLTAGE]
    if state is State.FAULT:
        if not allow_fault_reset:
            return None
        if previous_controlword & CW_FAULT_RESET:
            return CONTROLWORD[Command.DISABLE_VOLTAGE]     # falling edge, then try again
        return CONTROLWORD[Command.FAULT_RESET]
    return None


# ------------------------------------------------------------------------- drive side


class DriveStateMachine:
    """The state machine a drive runs (used by the virtual drive).

    Parameters
    ----------
    quick_stop_option : int
        0x605A. 1, 2: stop and go to Switch on disabled at the next :meth:`step` (our CST
        drive ramps torque to zero at once); 5, 6: stop and stay in Quick stop active,
        where Enable operation returns to Operation enabled (transition 16). Others are
        refused.
    """

    QUICK_STOP_OPTIONS = (1, 2, 5, 6)

    def __init__(self, quick_stop_option: int = 2):
        if quick_stop_option not in self.QUICK_STOP_OPTIONS:
            raise ValueError(f'quick_stop_option: must be one of {self.QUICK_STOP_OPTIONS}, '
                             f'got {quick_stop_option!r}')
        self.quick_stop_option = quick_stop_option
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.last_controlword = 0
        self.fault_code = 0
        self.fault_persistent = False
        self.history: list[int] = [0]          # transition numbers taken, 0 = power on

    @property
    def torque_enabled(self) -> bool:
        """Whether the power stage may produce torque."""
        return self.state in TORQUE_STATES

    def statusword(self, **flags) -> int:
        """Current statusword (see :func:`encode_statusword` for ``flags``)."""
        return encode_statusword(self.state, **flags)

    def _go(self, state: State, numbers) -> None:
        self.state = state
        self.history.extend((numbers,) if isinstance(numbers, int) else numbers)

    def on_controlword(self, cw: int) -> State:
        """Apply a received controlword; returns the new state."""
        cw = int(cw) & 0xFFFF
        rising = bool(cw & CW_FAULT_RESET) and not (self.last_controlword & CW_FAULT_RESET)
        self.last_controlword = cw
        if self.state is State.FAULT:
            if rising and not self.fault_persistent:
                self.fault_code = 0
                self._go(State.SWITCH_ON_DISABLED, 15)
            return self.state
        if self.state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
            return self.state
        cmd = decode_controlword(cw)
        nxt = TRANSITIONS.get((self.state, cmd))
        if nxt is None:
            return self.state
        if nxt[1] == (16,) and self.quick_stop_option not in (5, 6):
            return self.state
        self._go(*nxt)
        return self.state

    def fault(self, code: int, persistent: bool = False) -> None:
        """A fault with EMCY/0x603F ``code``: transition 13 from any state but Fault.

        A ``persistent`` fault refuses fault resets until :meth:`clear_fault_cause`.
        """
        self.fault_persistent = self.fault_persistent or persistent
        if self.state in FAULT_STATES:
            return
        self.fault_code = int(code) & 0xFFFF
        self._go(State.FAULT_REACTION_ACTIVE, 13)

    def clear_fault_cause(self) -> None:
        """The cause of a persistent fault went away; a fault reset may now succeed."""
        self.fault_persistent = False

    def step(self) -> State:
        """Automatic transitions, once per drive cycle (the virtual drive: once per SYNC).

        0+1 after power on, 14 once the fault reaction is done, 12 once a quick stop with
        option 1/2 has stopped (our torque drive stops within the cycle).
        """
        if self.state is State.NOT_READY_TO_SWITCH_ON:
            self._go(State.SWITCH_ON_DISABLED, 1)
        elif self.state is State.FAULT_REACTION_ACTIVE:
            self._go(State.FAULT, 14)
        elif self.state is State.QUICK_STOP_ACTIVE and self.quick_stop_option in (1, 2):
            self._go(State.SWITCH_ON_DISABLED, 12)
        return self.state


# ------------------------------------------------------------------------ fault codes

#: Error codes (0x603F, EMCY) of CiA 301/402 that an EPOS-like drive raises, by exact code.
FAULT_CODES: dict[int, str] = {
    0x0000: 'no error / error reset',
    0x1000: 'generic error',
    0x2310: 'continuous over current',
    0x2320: 'short circuit / earth leakage',
    0x3210: 'DC link over-voltage',
    0x3220: 'DC link under-voltage',
    0x4210: 'excess temperature device',
    0x5113: 'supply low voltage',
    0x6100: 'internal software error',
    0x7320: 'position sensor error',
    0x8110: 'CAN overrun (objects lost)',
    0x8120: 'CAN in error passive mode',
    0x8130: 'life guard error or heartbeat error',
    0x8140: 'recovered from bus off',
    0x8250: 'RPDO timeout',
    0x8611: 'following error',
    0xFF00: 'device specific',
}
#: Classes by the high nibble/byte, as the standard's table (for codes not listed above).
_FAULT_CLASSES = ((0xFF00, 0x1000, 'generic error'), (0xF000, 0x2000, 'current'),
                  (0xF000, 0x3000, 'voltage'), (0xF000, 0x4000, 'temperature'),
                  (0xFF00, 0x5000, 'device hardware'), (0xF000, 0x6000, 'device software'),
                  (0xFF00, 0x7000, 'additional modules'), (0xF000, 0x8000, 'monitoring'),
                  (0xFF00, 0x9000, 'external error'), (0xFF00, 0xF000, 'additional functions'),
                  (0xFF00, 0xFF00, 'device specific'))


def describe_fault(code: int) -> str:
    """Human text for an error code, e.g. ``'0x2310 continuous over current'``."""
    code = int(code) & 0xFFFF
    text = FAULT_CODES.get(code)
    if text is None:
        text = next((t for mask, v, t in _FAULT_CLASSES if code & mask == v), 'unknown')
    return f'0x{code:04X} {text}'


def error_register(code: int) -> int:
    """Error register (0x1001) bits for a fault ``code``: bit 0 generic plus its class bit."""
    code = int(code) & 0xFFFF
    if code == 0:
        return 0
    reg = 0x01
    cls = code & 0xF000
    reg |= {0x2000: 0x02, 0x3000: 0x04, 0x4000: 0x08, 0x8000: 0x10}.get(cls, 0)
    if code & 0xFF00 == 0xFF00:
        reg |= 0x80
    return reg
