"""MAVLink 2 message signing (devguide ``guide/message_signing``): the key file, the timestamps, and the
messages that may arrive unsigned. Standard library + pymavlink's signing state; no socket.

Shared by the guidance node's links (``node/link.py``) and the emulator (``sim_autopilot/network.py``
imports :func:`load_signing_key` from here), so both read a key file the same way; the node never imports
the emulator.

Key file: 32 raw bytes, 64 hex digits, or else a passphrase (key = SHA-256 of the stripped UTF-8 text, as
MAVProxy's ``signing setup PASSPHRASE`` computes it). The key is never logged or sent; errors name the file.

Timestamps (10 us units since 2015-01-01 GMT): every message leaves with ``max(last + 1, clock)``, so the
stream never goes backwards even if the clock is stepped back, and an idle link does not fall behind (as
MAVProxy keeps its links at least at the clock). One signing state serves the link's encoder and parser, so
a good signed message from the autopilot also raises the node's timestamp (pymavlink does this on receive),
which heals a companion clock that is behind the autopilot's. Optionally the last timestamp is kept in a
state file and the next start begins 20 s past it (ArduPilot's rule for its stored timestamp, with the node's
shorter save period).
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

EPOCH_2015_S = 1420070400           # the signing epoch, 2015-01-01 00:00:00 GMT, in Unix seconds
KEY_LEN = 32
SAVE_PERIOD_S = 10.0                # how often the state file is rewritten while messages leave
# a timestamp read back from the state file is advanced by two save periods (ArduPilot: 60 s past a value saved
# every 30 s), past anything sent after the last save; not more: a node far ahead of a GPS-timed autopilot
# (over a minute) refuses the autopilot's stream as a new stream too far behind (the devguide's replay rule)
RESTART_MARGIN = int(2 * SAVE_PERIOD_S * 100_000)
# what ArduPilot accepts unsigned on a signed channel other than USB (GCS_Signing.cpp accept_list; MAVProxy's
# signing module allows the same two): RADIO_STATUS (#109) and RADIO (#166), from radios that cannot sign.
# The node reads neither; anything else unsigned or wrongly signed is refused and counted.
UNSIGNED_OK_IDS = frozenset({109, 166})
# with a key the node's UDP link decodes these too (it otherwise drops ids it does not use before decoding),
# so that a forged command or setpoint sent to the node is refused and counted, not just skipped:
# SET_MODE 11, PARAM_SET 23, MISSION_ITEM 39, COMMAND_INT 75, COMMAND_LONG 76, SET_POSITION_TARGET_LOCAL_NED 84,
# SET_POSITION_TARGET_GLOBAL_INT 86, SETUP_SIGNING 256
CHECKED_IDS = frozenset({11, 23, 39, 75, 76, 84, 86, 256})


class SigningKeyError(ValueError):
    """A key file that cannot be used; the message names the file and the fix, never the key."""


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``: 32 raw bytes, 64 hex digits, or a text passphrase (SHA-256 of it)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as err:
        raise SigningKeyError(f"signing key file {p}: {err.strerror or err}; give a readable file with 32 bytes, "
                              "64 hex digits or a passphrase") from None
    if len(raw) == KEY_LEN:
        key = raw
    else:
        try:
            text = raw.decode("utf-8").strip()
        except UnicodeDecodeError:
            raise SigningKeyError(f"signing key file {p}: {len(raw)} bytes of binary; give exactly 32 raw bytes, "
                                  "64 hex digits or a text passphrase") from None
        if not text:
            raise SigningKeyError(f"signing key file {p}: empty; write 32 bytes, 64 hex digits or a passphrase")
        try:
            key = bytes.fromhex(text) if len(text) == 2 * KEY_LEN else b""
        except ValueError:
            key = b""
        if len(key) != KEY_LEN:
            key = hashlib.sha256(text.encode("utf-8")).digest()
    if not any(key):
        raise SigningKeyError(f"signing key file {p}: an all-zero key (it disables signing on the autopilot); "
                              "give a real key")
    return key


def signing_now(now_s: float | None = None) -> int:
    """The signing clock: 10 us units since 2015-01-01 GMT (0 for a clock before it, e.g. no RTC)."""
    t = time.time() if now_s is None else now_s
    return max(0, int((t - EPOCH_2015_S) * 100_000))


NEW_STREAM_LAG = 60 * 100_000       # a new stream may start at most 1 minute behind the link's timestamp


def check_signature(state: Any, msgbuf: bytes | bytearray, src_system: int, src_component: int) -> bool:
    """The devguide's check in the C library's order: the signature first, then the timestamp (new per
    (link id, sysid, compid) stream, or a new stream at most a minute behind); only a good packet moves the
    stream's timestamp and the link's. pymavlink 2.4 records the timestamp before it compares the signature,
    so one forged packet with a future timestamp would shut the genuine stream out."""
    if hashlib.sha256(state.secret_key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
        return False
    stamp = int.from_bytes(msgbuf[-12:-6], "little")
    stream = (msgbuf[-13], src_system, src_component)
    last = state.stream_timestamps.get(stream)
    if (stamp <= last) if last is not None else (stamp + NEW_STREAM_LAG < state.timestamp):
        return False
    state.stream_timestamps[stream] = stamp
    if stamp > state.timestamp:
        state.timestamp = stamp
    return True


def accept_unsigned(_mav: Any, msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback``: called for unsigned and for wrongly signed packets."""
    return msg_id in UNSIGNED_OK_IDS


class LinkSigning:
    """The signing of one link: attach it to the pymavlink ``MAVLink`` objects that encode and parse
    (they then share one state), call :meth:`before_send` before each pack. ``rejected`` counts the
    packets the parser refused (unsigned or wrongly signed, or replayed with an old timestamp)."""

    def __init__(self, key: bytes, link_id: int = 0, state_file: str | Path | None = None,
                 clock: Callable[[], int] = signing_now) -> None:
        self.key, self.link_id, self.clock = key, link_id, clock
        self.state_file = Path(state_file) if state_file is not None else None
        self.state: Any = None             # the shared pymavlink MAVLinkSigning, from the first attach
        self._saved_at = 0.0
        self._start = clock()
        if self.state_file is not None:
            self._start = max(self._start, self._read_state() + RESTART_MARGIN)

    def _read_state(self) -> int:
        try:
            return int(self.state_file.read_text().split()[0])    # type: ignore[union-attr]
        except (OSError, ValueError, IndexError):
            return -RESTART_MARGIN        # no usable state yet: start at the clock

    def attach(self, mav: Any) -> None:
        """Sign with, and check against, this link's key (the same state for every attached object)."""
        if self.state is None:
            s = mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = self.key, True, self.link_id
            s.allow_unsigned_callback = accept_unsigned
            s.timestamp = max(s.timestamp, self._start)
            self.state = s
        else:
            mav.signing = self.state
        state = self.state
        mav.check_signature = lambda msgbuf, src_system, src_component: check_signature(
            state, msgbuf, src_system, src_component)

    def before_send(self) -> None:
        """Keep the next timestamp at least at the clock (pymavlink adds 1 per message); save it now and then."""
        s = self.state
        now = self.clock()
        if now > s.timestamp:
            s.timestamp = now
        if self.state_file is not None:
            wall = time.monotonic()
            if wall - self._saved_at >= SAVE_PERIOD_S:
                self._saved_at = wall
                self.save()

    def save(self) -> None:
        """Write the next timestamp to the state file (atomically; a failure is not fatal: the clock remains)."""
        if self.state_file is None or self.state is None:
            return
        tmp = self.state_file.with_name(self.state_file.name + ".tmp")
        try:
            tmp.write_text(f"{self.state.timestamp}\n")
            os.replace(tmp, self.state_file)
        except OSError:
            pass

    @property
    def rejected(self) -> int:
        return 0 if self.state is None else int(self.state.reject_count)
