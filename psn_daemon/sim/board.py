"""The simulated PSN board: firmware + electronics + world + faults behind a pseudo-terminal.

:class:`SimBoard` runs in a background thread and is what ``psn-daemon sim`` and the tests use::

    with SimBoard("config/scenarios/paper_4_1_stationary.yaml", fast=True) as board:
        port = serial.Serial(board.port, timeout=1.0)   # exactly like /dev/ttyACM0
        ...

Two pacing modes:

- real time (default): the simulation clock is the host's monotonic clock; sweeps leave at
  their board-clock instants. If the host does not read, the firmware's transmit buffer fills
  and frames are dropped (counted in STATUS.dropped_tx), as on the real board.
- fast (``fast=True``): while streaming, the simulation clock is virtual and jumps ahead as
  soon as the pty has room, so the host's reading speed paces the run (nothing is dropped for
  want of buffer). While idle, it follows the wall clock, so STATUS keeps its period and a
  host's timeouts behave. Stalls and reconnect delays are wall-clock in both modes.

Output waits for the host: until the host has written its first bytes on a pty, what the board
sends stays in its buffer (a CDC-ACM board waits for the host to open the port; pyserial flushes
the input queue on open, so anything sent earlier would be lost anyway).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from psn_daemon.config.loader import load_config
from psn_daemon.config.types import PsnConfig
from psn_daemon.errors import ConfigError
from psn_daemon.sim.board_config import BoardSimConfig
from psn_daemon.sim.faults import (
    DisconnectFault,
    FaultInjector,
    FaultsConfig,
    GarbageFault,
    RebootFault,
    StallFault,
)
from psn_daemon.sim.firmware import Firmware
from psn_daemon.sim.pty_transport import PtyTransport
from psn_daemon.sim.scenario import Scenario, load_scenario
from psn_daemon.sim.sweep import apply_sweep
from psn_daemon.sim.world import World

log = logging.getLogger(__name__)

#: Fast mode: produce more sweeps when fewer than this many bytes wait to be sent.
FAST_LOW_WATER = 8192
#: Fast mode: sweeps produced per step.
FAST_BATCH = 64
#: Longest the loop sleeps when nothing is due, s (bounds the reaction time to stop()).
MAX_WAIT_S = 0.02
#: Bytes handed to the pty per write call.
WRITE_CHUNK = 16384


class SimBoard:
    """The simulated board as a context manager; ``start()`` / ``stop()`` (idempotent).

    :param scenario: a :class:`Scenario` or the path of a scenario YAML.
    :param cfg: the PSN config whose sensors the board's channels are; default: the
        scenario's ``config:``.
    :param fast: as-fast-as-possible pacing (see the module docstring).
    :param link: maintain a symlink at this path to the current pty (survives re-plugs).
    :param board: override the scenario's ``board:`` section.
    :param faults: override the scenario's ``faults:`` section.
    :param seed: override the scenario's seed (electronics noise; faults use seed + 1 unless
        the faults section sets its own).
    """

    def __init__(self, scenario: Scenario | str | Path, cfg: PsnConfig | None = None, *,
                 fast: bool = False, link: str | Path | None = None,
                 board: BoardSimConfig | None = None, faults: FaultsConfig | None = None,
                 seed: int | None = None) -> None:
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        psn = load_config(sc.config_path) if cfg is None else cfg
        sc = apply_sweep(sc, psn)
        self.scenario = sc
        self.board_cfg = board or sc.sections.get("board") or BoardSimConfig()
        self.faults_cfg = faults or sc.sections.get("faults") or FaultsConfig()
        self.world = World(sc, psn, self.faults_cfg)
        seed = sc.seed if seed is None else seed
        n_slots = self.world.m * self.board_cfg.electronics.mux_slot_us
        if n_slots * self.board_cfg.max_rate_hz > 1e6:
            raise ConfigError(f"max_rate_hz {self.board_cfg.max_rate_hz} leaves less than the "
                              f"{n_slots:g} µs a sweep of {self.world.m} channels takes "
                              "(mux_slot_us)", path=sc.source, key="board.max_rate_hz")
        fseed = self.faults_cfg.seed if self.faults_cfg.seed is not None else seed + 1
        self.injector = FaultInjector(self.faults_cfg, np.random.default_rng(fseed))
        self.firmware = Firmware(self.board_cfg, self.world, np.random.default_rng(seed),
                                 self.injector, limit_tx=not fast)
        self.fast = fast
        self.transport = PtyTransport(link)
        #: Set once the scenario's last sweep has been written to the pty (not merely produced),
        #: so a host that drains until it sees nothing new has everything.
        self.finished = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._error: BaseException | None = None
        self.connected = threading.Event()

    # -- public API ---------------------------------------------------------------------------

    @property
    def port(self) -> str:
        """The path the host opens: the link if given, else the current ``/dev/pts/N``."""
        return self.transport.port

    @property
    def pty_path(self) -> str | None:
        """The current pty's slave path (changes on a re-plug), or None while unplugged."""
        return self.transport.path if self.transport.is_open else None

    def start(self) -> SimBoard:
        """Open the pty and start the board thread; returns self. Calling it twice is an error."""
        if self._thread is not None:
            raise RuntimeError("SimBoard already started")
        self.transport.open()
        self.connected.set()
        self._thread = threading.Thread(target=self._run, name="psn-sim-board", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close the pty (the host sees an unplug). Idempotent."""
        self._stop.set()
        t = self._thread
        if t is not None and t.is_alive() and t is not threading.current_thread():
            t.join(timeout_s)
        self.transport.close()
        self.connected.clear()

    def __enter__(self) -> SimBoard:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait_finished(self, timeout_s: float | None = None) -> bool:
        """Block until the scenario's ``duration_s`` has been streamed (its last sweep written
        to the pty); False on timeout."""
        return self.finished.wait(timeout_s)

    @property
    def error(self) -> BaseException | None:
        """The exception that ended the board thread, if one did."""
        return self._error

    def stats(self) -> dict[str, Any]:
        """Firmware and fault-injection counters (a snapshot)."""
        with self._lock:
            out = {f"board_{k}": v for k, v in asdict(self.firmware.counters).items()}
            out.update({f"fault_{k}": v for k, v in asdict(self.injector.counters).items()})
            out["pty_opens"] = self.transport.opens
        return out

    # -- the loop ---------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # reported through .error; the host sees an unplug
            self._error = exc
            log.exception("simulated board crashed")
            self.transport.close()

    def _loop(self) -> None:
        fw = self.firmware
        tr = self.transport
        mono0 = last = time.monotonic()
        sim = 0.0
        host_seen = False
        stall_until = 0.0                  # wall clock
        stall: StallFault | None = None
        stall_sim0 = 0.0                   # simulation time at which the stall began
        reconnect_at: float | None = None  # wall clock, while unplugged
        unplugged = False
        written = 0                        # bytes handed to the pty, total
        end_mark: int | None = None        # ``written`` once the scenario's end is on the wire
        while not self._stop.is_set():
            now = time.monotonic()
            stalled = now < stall_until
            if not self.fast:
                sim = now - mono0
            elif not fw.streaming or unplugged or (stalled and stall is not None and not stall.buffered):
                sim += now - last
            last = now
            if stall is not None and not stalled:       # a stall just ended
                if not stall.buffered:
                    if self.fast:   # the virtual clock missed exactly the stall's length
                        sim = max(sim, stall_sim0 + stall.duration_ms / 1000.0)
                    fw.skip_until(sim)
                stall = None
            with self._lock:
                for ev in self.injector.due(fw.scenario_s(sim)):
                    if isinstance(ev, StallFault):
                        stall, stall_until, stalled = ev, now + ev.duration_ms / 1000.0, True
                        stall_sim0 = sim
                        fw._log(30, f"main loop stalled {ev.duration_ms:g} ms (fault injection)", sim)
                    elif isinstance(ev, RebootFault):
                        fw.boot(sim, resume=ev.resume)
                    elif isinstance(ev, GarbageFault):
                        fw.tx += self.injector.garbage(ev.n_bytes)
                    elif isinstance(ev, DisconnectFault) and not unplugged:
                        tr.close()
                        self.connected.clear()
                        unplugged, host_seen = True, False
                        reconnect_at = (None if ev.reconnect_after_s is None
                                        else now + ev.reconnect_after_s)
                if unplugged:
                    if reconnect_at is not None and now >= reconnect_at:
                        tr.open()
                        fw.tx.clear()
                        fw.boot(sim)
                        self.injector.counters.reconnects += 1
                        unplugged, reconnect_at = False, None
                        self.connected.set()
                    else:
                        self._sleep_unplugged(fw, sim, reconnect_at, now)
                        continue
                data = tr.read()
                if data:
                    host_seen = True
                    fw.receive(data, sim)
                if not (stalled and stall is not None and not stall.buffered):
                    sim = self._produce(fw, sim)
                if not host_seen:
                    self._trim_unheard(fw)
                sending = host_seen and not stalled and bool(fw.tx)
                if sending:
                    n = tr.write(memoryview(fw.tx)[:WRITE_CHUNK])
                    del fw.tx[:n]
                    written += n
                    sending = bool(fw.tx)
                if not fw.streaming and fw.world_t0_s is not None and not fw.finished \
                        and fw.scenario_s(sim) >= self.world.duration_s:
                    fw.finish(sim)
                if fw.finished and end_mark is None:
                    end_mark = written + len(fw.tx)
                if end_mark is not None and written >= end_mark and not self.finished.is_set():
                    self.finished.set()
            timeout = self._timeout(fw, sim, now, stalled, stall_until, sending)
            if timeout > 0 or sending:
                tr.wait(timeout, want_write=sending)

    def _produce(self, fw: Firmware, sim: float) -> float:
        """Queue the frames due; in fast mode first advance the virtual clock. Returns sim."""
        if not self.fast:
            fw.produce(sim)
            return sim
        if fw.streaming and len(fw.tx) < FAST_LOW_WATER:
            target = fw.next_due_s() + FAST_BATCH / max(fw.rate_hz, 1)
            nxt = self.injector.next_event_s()
            if nxt is not None and fw.world_t0_s is not None:
                target = min(target, fw.world_t0_s + nxt)
            sim = max(sim, target)
            fw.produce(sim, max_sweeps=4 * FAST_BATCH)
        else:
            fw.produce(sim)
        return sim

    def _timeout(self, fw: Firmware, sim: float, now: float, stalled: bool, stall_until: float,
                 sending: bool) -> float:
        """How long the loop may sleep, s."""
        if stalled:
            return min(MAX_WAIT_S, stall_until - now)
        if self.fast and fw.streaming:
            return MAX_WAIT_S if sending else 0.0
        due = fw.next_due_s() - sim
        return min(MAX_WAIT_S, max(due, 0.0))

    def _sleep_unplugged(self, fw: Firmware, sim: float, reconnect_at: float | None, now: float) -> None:
        wait = MAX_WAIT_S if reconnect_at is None else min(MAX_WAIT_S, max(0.0, reconnect_at - now))
        self._stop.wait(wait)

    def _trim_unheard(self, fw: Firmware) -> None:
        """Before the host speaks, keep at most one buffer of the newest whole frames."""
        excess = len(fw.tx) - self.board_cfg.tx_buffer_bytes
        if excess > 0:
            cut = fw.tx.find(0, excess)
            del fw.tx[: (cut + 1) if cut >= 0 else len(fw.tx)]
