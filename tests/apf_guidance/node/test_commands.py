"""COMMAND_LONG with COMMAND_ACK: results, retries with confirmation, TEMPORARILY_REJECTED, IN_PROGRESS."""

import asyncio

from apf_guidance.node.commands import Commander, result_name


async def _gate():
    return None


def _commander(answer, retries=2):
    sent, reports = [], []
    cmd = None

    def send(cid, conf, p):
        sent.append((cid, conf, p))
        r = answer(conf)
        if r is not None:
            asyncio.get_running_loop().call_soon(cmd.on_ack, cid, r)

    cmd = Commander(send, _gate, lambda k, t: reports.append(t), timeout_s=0.02, retries=retries)
    return cmd, sent, reports


async def test_accepted_first_time():
    cmd, sent, rep = _commander(lambda conf: 0)
    assert await cmd.command("arm", 400, 1) == 0
    assert sent == [(400, 0, (1.0, 0, 0, 0, 0, 0, 0))] and rep == ["arm: ACCEPTED"]


async def test_timeouts_retry_with_confirmation_then_give_up():
    cmd, sent, rep = _commander(lambda conf: None)
    assert await cmd.command("arm", 400, 1) is None
    assert [c for _, c, _ in sent] == [0, 1, 2] and "no COMMAND_ACK after 3 attempts" in rep[0]


async def test_temporarily_rejected_is_retried_and_denied_ends():
    cmd, sent, rep = _commander(lambda conf: 1 if conf == 0 else 0)
    assert await cmd.command("mode", 176, 1, 6) == 0 and len(sent) == 2
    cmd, sent, rep = _commander(lambda conf: 2)
    assert await cmd.command("mode", 176, 1, 6) == 2 and len(sent) == 1 and "DENIED" in rep[0]
    assert result_name(4) == "FAILED" and result_name(99) == "MAV_RESULT 99"


async def test_in_progress_extends_the_wait():
    cmd, sent, rep = _commander(lambda conf: None)

    def send(cid, conf, p):
        sent.append(conf)
        loop = asyncio.get_running_loop()
        loop.call_later(0.01, cmd.on_ack, cid, 5)       # IN_PROGRESS within the timeout
        loop.call_later(0.03, cmd.on_ack, cid, 0)       # the result after it
    cmd._send = send
    assert await cmd.command("takeoff", 22, quiet=True) == 0 and sent == [0]
