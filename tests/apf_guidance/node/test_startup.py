"""What the node says while it starts (apf_guidance/node/startup.py): pure messages, the default-level filter."""

import errno
import logging

from apf_guidance.node import startup


def test_os_errors_name_the_place_and_the_flag_to_change():
    busy = startup.describe_os_error(OSError(errno.EADDRINUSE, "in use"), "udp 127.0.0.1:14553", "--udp PORT")
    assert busy.startswith("udp 127.0.0.1:14553 is already in use") and busy.endswith("give another --udp PORT")
    assert "not on this machine" in startup.describe_os_error(OSError(errno.EADDRNOTAVAIL, "x"), "w", "--udp-host")
    assert "above 1023" in startup.describe_os_error(OSError(errno.EACCES, "x"), "w", "--udp PORT")
    assert startup.describe_os_error(OSError(errno.EIO, "I/O error"), "w", "--connect").endswith("check --connect")


def test_only_other_autopilots_count_as_heard():
    heard = {(3, 1): 2, (4, 1): 2, (4, 191): 18, (255, 190): 6, (7, 1): 6, (9, 1): 18}
    assert startup.heard_autopilots(heard, own=3) == [4]


def test_waiting_message_says_why():
    assert "is --sysid right" in startup.waiting_message(3, "udp 127.0.0.1:1", 5.2, [1, 2], 10)
    assert "heard sysids [1, 2]" in startup.waiting_message(3, "udp 127.0.0.1:1", 5.2, [1, 2], 10)
    assert "after 5 s" in startup.waiting_message(3, "udp 127.0.0.1:1", 5.2, [], 0)


def test_default_level_passes_state_changes_and_warnings_only():
    f = startup._DefaultLevel()

    def rec(level, msg, args, name="apf_guidance.node"):
        return logging.LogRecord(name, level, __file__, 1, msg, args, None)

    assert f.filter(rec(logging.INFO, "sysid %d: %s: %s", (3, "takeover", "pilot took over")))
    assert not f.filter(rec(logging.INFO, "sysid %d: %s: %s", (3, "drop", "neighbour lost")))
    assert f.filter(rec(logging.WARNING, "anything %s", ("x",)))
    assert not f.filter(rec(logging.INFO, "chatter %s", ("x",), name="other"))
