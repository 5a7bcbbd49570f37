"""The approval loop's bench: steps to coaxial in auto mode from seeded starts."""

from __future__ import annotations

import numpy as np

def loop_bench(starts: int = 20, *, speed_mm_s: float = 200.0, speed_deg_s: float = 50.0) -> tuple[str, bool]:
    """The approval loop in auto mode on the simulated station, from seeded misalignments,
    for each alignment mode and each arm kind: cartesian arms (6 degrees of freedom) and
    the 4-axis joint positioner (two tilts, two cross shifts, soft limits; homed first).

    Motions run at ``speed_*`` (ten times the default) to keep the bench short; the
    actuation error stays the default 2 %. Returns the table and whether every start
    became coaxial within the step budget (4 in hold mode, 6 in reference mode).
    """
    import tempfile

    from app.config import StationConfig
    from app.homing import home_arm
    from app.loop import State
    from app.station import Station

    budget = {"hold": 4, "reference": 6}
    lines = ["arms       mode       seed  start deg  start mm  steps  final deg  final mm  result",
             "---------  ---------  ----  ---------  --------  -----  ---------  --------  ------"]
    all_ok = True
    summary = []
    for kind in ("cartesian", "joint"):
        for mode in ("hold", "reference"):
            steps_needed = []
            for seed in range(starts):
                cfg = StationConfig.model_validate({
                    "sim": {"seed": seed, "speed_mm_s": speed_mm_s, "speed_deg_s": speed_deg_s, "arm_kind": kind},
                    "alignment": {"mode": mode}, "loop": {"max_auto_steps": 10}})
                with tempfile.TemporaryDirectory() as tmp:
                    station = Station(cfg, tmp).start()
                    try:
                        loop = station.loop
                        loop.wait_for(lambda l: l.state in (State.PROPOSED, State.ALIGNED, State.FAULT), 60.0)
                        for arm in station.controllers.arms:
                            if not station.controllers.homed(arm):
                                home_arm(arm, loop=loop, controllers=station.controllers, audit=station.audit,
                                         who="bench")
                        loop.set_auto(True, "bench")
                        loop.wait_for(lambda l: l.state in (State.ALIGNED, State.FAULT) or not l.auto, 120.0)
                        history = list(loop.history)
                        state, reason = loop.state, loop.reason
                    finally:
                        station.stop()
                n = len(history)
                ok = state == State.ALIGNED and n <= budget[mode]
                all_ok &= ok
                steps_needed.append(n if ok else None)
                first, last = (history[0]["before"], history[-1]["measured"]) if history else ({}, {})
                lines.append(f"{kind:<9}  {mode:<9}  {seed:>4}  {first.get('angle_deg', float('nan')):>9.3f}  "
                             f"{first.get('offset_mm', float('nan')):>8.2f}  {n:>5}  "
                             f"{last.get('angle_deg', float('nan')):>9.4f}  {last.get('offset_mm', float('nan')):>8.3f}  "
                             f"{'ok' if ok else state.value + ': ' + reason}")
            done = [x for x in steps_needed if x is not None]
            summary.append(f"{kind} arms, {mode}: coaxial within {budget[mode]} steps in {len(done)}/{starts} starts"
                           + (f"; steps median {np.median(done):.0f}, max {max(done)}" if done else ""))
    return "\n".join(lines + [""] + summary), all_ok
