"""Run a cell: build it from config, bring it through Reset and Start, and drive it to the end.

Used by `cell run` (production devices, until stopped) and `cell dry-run` (every device swapped for
its twin, for N parts, with a ground-truth summary at the end).
"""

from __future__ import annotations

import asyncio
import logging
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cell import records
from cell.config import CellConfig
from cell.controller import CellController
from cell.cycle import CellCycle, PartOutcome
from cell.report import build_report
from cell.vision import Vision
from cell.wiring import Wired, build_cell

log = logging.getLogger(__name__)

END_STATES = ("Complete", "Held", "Aborted", "Stopped", "Suspended")


@dataclass
class RunOptions:
    dry_run: bool = True
    parts: int = 0  # 0 = until stopped
    speed: float | None = None
    seed: int | None = None
    faults: str | None = None
    database: str | None = None
    auto_unhold_s: float | None = None  # dry runs: a simulated operator acknowledges a Hold after this
    max_unholds: int = 5
    timeout_s: float | None = None  # wall-clock safety net for tests
    world_hook: Callable | None = None  # tests and benches: change the simulated world's params
    wires: bool = True  # simulated devices behind their real wire protocol (False: in-process twins)
    device_hook: Callable | None = None  # tests: swap a device of the built cell (gets the Wired)


def ledger_path(config: CellConfig, options: RunOptions) -> Path:
    if options.database:
        return Path(options.database)
    path = Path(config.records.database)
    return path.with_name(path.stem + ".dry-run" + path.suffix) if options.dry_run else path


class CellRun:
    """A cell built from config, with its controller; `go()` runs it to an end state."""

    def __init__(self, config: CellConfig, options: RunOptions):
        self.config = config
        self.options = options
        self.wired: Wired = build_cell(
            config, dry_run=options.dry_run, seed=options.seed, speed=options.speed,
            parts=options.parts, faults=options.faults, world_hook=options.world_hook,
            wires=options.wires,
        )
        if options.device_hook is not None:
            options.device_hook(self.wired)
        self.ledger = records.Ledger(ledger_path(config, options), clock=self.wired.clock.now)
        self.vision = Vision(config)
        self.cycle = CellCycle(config, self.wired.devices, self.wired.clock, self.ledger, self.vision,
                               ground_truth=self.wired.ground_truth)
        self.controller = CellController(config, self.wired.devices, self.wired.clock, self.ledger,
                                         self.cycle, target_parts=options.parts)
        self.controller.more_parts_coming = self.wired.more_parts_coming
        self.unholds = 0
        self.started_wall = time.perf_counter()

    async def go(self, on_outcome: Callable[[PartOutcome], None] | None = None) -> dict:
        ctl = self.controller
        if on_outcome:
            ctl.on_outcome.append(on_outcome)
        await self.wired.start()
        ctl.start_supervisor()
        self._install_signal_handlers()
        try:
            ctl.command("reset", "run start")
            state = await ctl.wait_for_state("Idle", "Aborted", "Stopped", timeout=self.options.timeout_s)
            if state == "Idle":
                ctl.command("start", "run start")
                await self._drive_to_end()
        finally:
            self._remove_signal_handlers()
            await ctl.shutdown()
            await self.wired.stop()
        return self.report()

    async def _drive_to_end(self) -> None:
        ctl = self.controller
        deadline = None if self.options.timeout_s is None else time.perf_counter() + self.options.timeout_s
        while True:
            remaining = None if deadline is None else max(0.1, deadline - time.perf_counter())
            state = await ctl.wait_for_state(*END_STATES, timeout=remaining)
            if state == "Suspended" and self.wired.more_parts_coming():
                await self._wait_leave("Suspended", remaining)
                continue
            if state == "Held" and self._may_auto_unhold():
                await self.wired.clock.sleep(self.options.auto_unhold_s)
                self.unholds += 1
                log.info("simulated operator: Unhold #%d after %.1f s", self.unholds, self.options.auto_unhold_s)
                ctl.command("unhold", "simulated operator acknowledged the hold")
                continue
            return

    async def _wait_leave(self, state: str, timeout: float | None) -> None:
        ctl = self.controller

        async def _leave():
            while ctl.state == state and self.wired.more_parts_coming():
                ctl._changed.clear()
                try:
                    await asyncio.wait_for(ctl._changed.wait(), 0.5)
                except TimeoutError:
                    pass

        await asyncio.wait_for(_leave(), timeout)

    def _may_auto_unhold(self) -> bool:
        return (
            self.options.dry_run
            and self.options.auto_unhold_s is not None
            and self.unholds < self.options.max_unholds
        )

    # --- Ctrl-C: first Stop (finish the part in hand), second Abort ---------------------------------

    def _install_signal_handlers(self) -> None:
        self._interrupts = 0
        try:
            loop = asyncio.get_running_loop()
            loop.add_signal_handler(signal.SIGINT, self._on_interrupt)
            loop.add_signal_handler(signal.SIGTERM, self._on_interrupt)
            self._signals = True
        except (NotImplementedError, RuntimeError, ValueError):
            self._signals = False  # not the main thread (tests)

    def _remove_signal_handlers(self) -> None:
        if getattr(self, "_signals", False):
            loop = asyncio.get_running_loop()
            loop.remove_signal_handler(signal.SIGINT)
            loop.remove_signal_handler(signal.SIGTERM)

    def _on_interrupt(self) -> None:
        self._interrupts += 1
        ctl = self.controller
        command = "stop" if self._interrupts == 1 else "abort"
        log.warning("interrupt: %s (press Ctrl-C again to abort)" if command == "stop" else "interrupt: %s", command)
        if command in ctl.packml.allowed_commands():
            ctl.command(command, f"operator interrupt ({command})")

    # --- results -----------------------------------------------------------------------------------

    def report(self) -> dict:
        ctl = self.controller
        meta = {
            "station": self.config.station,
            "mode": "dry-run" if self.options.dry_run else "run",
            "final_state": ctl.state,
            "final_cause": ctl.packml.cause if ctl.state in ("Held", "Aborted", "Suspended") else "",
            "faults": ctl.faults,
            "seed": self.wired.seed,
            "speed": self.wired.clock.speed,
            "sim_time_s": round(self.wired.clock.now() - self.wired.started_at, 3),
            "wall_time_s": round(time.perf_counter() - self.started_wall, 3),
            "model_prep_ms": round(self.vision.model_prep_ms, 1),
            "wires": dict(self.wired.wires),
            "transitions": [
                {"from": t.source, "to": t.dest, "by": t.trigger, "cause": t.cause} for t in ctl.transitions
            ],
        }
        return build_report(self.ledger, ctl.outcomes, self.wired.world_summary(), meta)

    def close(self) -> None:
        self.ledger.close()
        self.wired.close()
        self.vision.close()
