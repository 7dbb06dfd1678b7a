"""``companion demo``: the built-in simulator and the live companion, end to end.

The simulator (a ship rolling in a moderate sea, compasses disturbed by the ship's iron) serves
MAVLink over a real TCP socket at a speed-up; ``companion run --push --reboot`` collects, solves,
pushes the parameters with verification and reboots the vehicle; the heading error before (the
vehicle's original parameters) and after (the parameters the vehicle holds at the end) is
measured from the simulator's truth on independent headings and tilts.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from pathlib import Path

from companion.live import State

HEADLINE = "heading error rms: before {before:.2f} deg, after {after:.2f} deg"


@dataclass(frozen=True)
class DemoConfig:
    scenario: str
    speedup: float
    seed: int
    timeout_s: float
    out_dir: Path


async def _demo(cfg: DemoConfig) -> tuple[dict, dict, dict, str]:
    import sitl
    from sitl.server import SimServer, parse_endpoint

    from companion import service

    sim = sitl.Simulator(sitl.load_scenario(cfg.scenario), seed=cfg.seed)
    initial = sim.params.snapshot()
    async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"),
                         speedup=cfg.speedup) as server:
        stop_sim = asyncio.Event()
        sim_task = asyncio.create_task(server.run(stop=stop_sim))
        try:
            result = await service.run(service.RunConfig(  # the run's default push limits
                endpoint=f"tcp:127.0.0.1:{server.port}", push=True, reboot=True,
                solve_period_s=2.0, state_dir=cfg.out_dir / "state",
                backup_dir=cfg.out_dir / "backups", max_run_s=cfg.timeout_s,
                stop_after=(State.VERIFIED, State.ROLLED_BACK, State.FAILED, State.REFUSED)))
        finally:
            stop_sim.set()
            await sim_task
    return sim.truth(), initial, sim.params.snapshot(), result.state.value


def run_demo(cfg: DemoConfig) -> int:
    from sitl import evaluate

    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    truth, initial, final, state = asyncio.run(_demo(cfg))
    field = evaluate.local_field_ned_mG(truth)
    bias = evaluate.attitude_bias_deg(truth)
    before, after = [], []
    for c in truth["compasses"]:
        i = int(c["index"])
        before.append(evaluate.rms(evaluate.heading_error_deg(
            evaluate.vehicle_reader(truth, i, initial), field, attitude_bias_deg=bias)))
        after.append(evaluate.rms(evaluate.heading_error_deg(
            evaluate.vehicle_reader(truth, i, final), field, attitude_bias_deg=bias)))
        print(f"compass {i}: " + HEADLINE.format(before=before[-1], after=after[-1]))
    print(f"final state: {state}")
    print(HEADLINE.format(before=max(before), after=max(after)))
    return 0 if state == State.VERIFIED.value else 1
