"""The vehicle manager's decisions (pure ``on_status``) and its take-off sequences against a fake context."""

import asyncio

import pytest

from apf_guidance.node.flavours import BY_NAME
from apf_guidance.node.vehicle import VehicleManager, VehicleStatus

PX4, AP = BY_NAME["px4"], BY_NAME["ardupilot"]


def _st(fl, armed, custom):
    return VehicleStatus(fl, armed, fl.is_guided(custom), fl.mode_name(custom), custom, 4)


def _vm(arm=True):
    events = []
    return VehicleManager(arm, 5.0, 1.2, 0.9, lambda k, t: events.append((k, t))), events


def test_leaving_guided_while_commanding_is_a_takeover_for_good():
    vm, ev = _vm()
    vm.on_status(_st(PX4, True, 6 << 16), commanding=True)
    assert vm.in_control and ("control", "in control (OFFBOARD)") in ev
    vm.on_status(_st(PX4, True, 3 << 16), commanding=True)
    assert vm.hold and any(k == "takeover" for k, _ in ev)
    vm.on_status(_st(PX4, True, 6 << 16), commanding=True)     # handed back: in control, still no commands
    assert vm.in_control and vm.hold


def test_leaving_guided_while_not_commanding_is_a_failsafe_to_recover_from():
    vm, ev = _vm()
    vm.on_status(_st(AP, True, 4), commanding=True)
    vm.on_status(_st(AP, True, 17), commanding=False)         # BRAKE during an outage
    assert not vm.hold and vm.want_mode and any(k == "failsafe" for k, _ in ev)
    vm2, _ = _vm(arm=False)
    vm2.on_status(_st(AP, True, 4), True)
    vm2.on_status(_st(AP, True, 17), False)
    assert not vm2.want_mode                                   # without --arm it never asks


def test_setpoints_need_a_status_and_no_climb():
    vm, _ = _vm()
    assert not vm.setpoints_allowed()
    vm.on_status(_st(AP, False, 0), False)
    assert vm.setpoints_allowed()
    vm.climbing = True
    assert not vm.setpoints_allowed()


class Ctx:
    """The node as the take-off sequence sees it: commands are accepted and change the status at once."""

    def __init__(self, vm, fl):
        self.vm, self.fl, self.cmds, self.alt = vm, fl, [], 0.0
        self.armed, self.custom = False, 0 if fl is AP else 3 << 16

    async def command(self, name, cid, *p):
        self.cmds.append((cid, p))
        if cid == 400:
            self.armed = True
        elif cid == 176:
            self.custom = int(p[1]) if self.fl is AP else int(p[1]) << 16
        elif cid == 22:
            self.alt = p[6]
        self.vm.on_status(_st(self.fl, self.armed, self.custom), False)
        return 0

    async def wait_for(self, pred, timeout_s=None):
        for _ in range(100):
            if pred():
                return True
            await asyncio.sleep(0)
        return False

    def streaming_s(self):
        return 2.0

    def altitude_m(self):
        return self.alt

    def fresh(self):
        return True


@pytest.mark.parametrize("fl, order", [(PX4, [176, 400]), (AP, [400, 176, 22])])
async def test_take_off_order_per_flavour(fl, order):
    vm, _ = _vm()
    ctx = Ctx(vm, fl)
    vm.on_status(_st(fl, False, ctx.custom), False)
    task = asyncio.create_task(vm.run(ctx))
    await ctx.wait_for(lambda: len(ctx.cmds) >= len(order))
    for _ in range(20):
        await asyncio.sleep(0)
    task.cancel()
    assert [c for c, _ in ctx.cmds] == order
    assert vm.in_control and not vm.climbing
    if fl is AP:
        assert ctx.cmds[2][1][6] == 5.0
