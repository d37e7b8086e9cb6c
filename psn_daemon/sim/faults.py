"""Fault injection of the simulated board: the scenario's ``faults:`` section and its injector.

Registered in :data:`psn_daemon.sim.scenario.SCENARIO_SECTIONS`; absent means a faultless
board. Times ``at_s``, ``from_s`` and ``until_s`` are scenario time (s since the host's first
START, the clock of the scenario's trajectory); durations carry their unit.

.. code-block:: yaml

    faults:
      seed: 7                     # of the fault RNG; default: the scenario's seed + 1
      corrupt:                    # flip random bits in transmitted bytes
        byte_rate: 1.0e-4         # probability per byte
        from_s: 0.0               # optional window, scenario time
        until_s: 30.0             # (a list of such mappings: one burst each)
      drop:                       # frames generated (their seq consumed) but never sent
        frame_rate: 0.01          # probability per frame
        types: [samples]          # which frames: samples, truth, status, log, all (default samples)
        from_s: 0.0
        until_s: null
      stalls:                     # nothing leaves the board for a while
        - {at_s: 2.0, duration_ms: 300, buffered: false}
      disconnects:                # the pty closes, as on a USB unplug
        - {at_s: 5.0, reconnect_after_s: 1.0}   # null or absent: stays unplugged
      reboots:                    # watchdog reset: seq restarts at 0, the µs clock jumps
        - {at_s: 8.0, resume: false}            # resume: streaming resumes without a START
      garbage_at_boot_bytes: 64   # random bytes sent before the first frame after each boot
      garbage:                    # line noise: random bytes between two frames
        - {at_s: 9.0, bytes: 512}
      stuck:                      # a channel's reading freezes (a dead head, a broken wire)
        - {channel: 2, at_s: 1.0, until_s: null, value_mv: 37.0}  # value_mv absent: as read at at_s
      ambient_steps:              # the steady ambient light changes (a lamp, a shadow, the sun)
        - {at_s: 2.0, ambient_mv: 2800.0}                 # every channel
        - {at_s: 4.0, ambient_mv: 400.0, channels: [0, 1]}
      occlusions:                 # something blocks the lines of sight: no signal from the object
        - {channels: [0, 1], from_s: 1.0, until_s: 1.2}

Semantics, each visible on the wire:

- ``corrupt``: each transmitted byte is XORed with a random non-zero mask with probability
  ``byte_rate`` (CRC/COBS errors at the host, salvage of neighbouring frames).
- ``drop``: a dropped frame still consumes its sequence number (the host sees a seq gap).
- ``stalls``: for ``duration_ms`` of wall-clock time nothing is written (real and fast mode
  alike, so host read timeouts can be tested); with ``buffered: false`` the firmware also misses
  its sweeps (STATUS.overruns grows, SAMPLES timestamps jump, seq does not skip); with
  ``buffered: true`` the sweeps are taken and delivered in a burst afterwards.
- ``disconnects``: the pseudo-terminal is closed; pyserial on the host side then raises
  ``SerialException`` on its next read, exactly as on a USB unplug. After
  ``reconnect_after_s`` (wall clock) a new pty appears (re-pointing the ``--link`` symlink)
  and, as a bus-powered board does on re-plug, the board boots afresh.
- ``reboots``: the board restarts: seq from 0, the µs counter from ``board.clock.start_us``,
  idle unless ``resume``; a LOG ``boot`` frame announces it.
- ``garbage_at_boot_bytes``: the bootloader's noise, sent before the first frame after each
  boot (at first power-up: before the reply to the host's first command).
- ``garbage``: ``bytes`` random bytes (zeros included) queued after the frames already in the
  transmit buffer at ``at_s``; the frame after them is usually lost with them.

The last three change the signals rather than the link, and the offline world
(:meth:`psn_daemon.sim.world.World.sample`) has them too:

- ``stuck``: from ``at_s`` to ``until_s`` (null or absent: for good) channel ``channel``
  (0-based, the config's sensor order) sends the same count, gain and flags in every SAMPLES
  frame: the count that reads ``value_mv`` (mV at the demodulator output, converted at the gain
  in use at ``at_s``, no flags) or, without ``value_mv``, its first conversion at or after
  ``at_s``.
  Offline the sample is ``value_mv`` (without it: the noiseless sample at ``at_s``).
- ``ambient_steps``: from ``at_s`` the steady ambient light of ``channels`` (default every
  channel) is ``ambient_mv`` (the photo signal before the band-pass, as
  ``board.electronics.ambient_mv``), so the demodulator's residual steps by
  ``ambient_rejection`` times the change; above ``ambient_overload_mv`` the channel is
  overloaded. Offline (no front end, no steady residual) the sample gets that change of the
  residual, and is NaN while overloaded (the daemon drops a channel flagged AMBIENT_OVERLOAD).
- ``occlusions``: from ``from_s`` to ``until_s`` the object's true signal on ``channels`` is 0
  (the sensors see noise and ambient only), on the board and offline alike.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from psn_daemon.config.validate import Fields, Node
from psn_daemon.sim.electronics import AmbientStep, ElectronicsConfig

log = logging.getLogger(__name__)

FRAME_KINDS = ("samples", "truth", "status", "log", "reply")
_TYPES_CHOICES = (*FRAME_KINDS, "all")


@dataclass(frozen=True)
class Window:
    """A scenario-time window ``[from_s, until_s)``, s; ``until_s`` None is open-ended."""

    from_s: float = 0.0
    until_s: float | None = None

    def contains(self, t_s: float) -> bool:
        return t_s >= self.from_s and (self.until_s is None or t_s < self.until_s)


@dataclass(frozen=True)
class CorruptFault:
    """Per-byte bit flips with probability ``byte_rate`` inside ``window``."""

    byte_rate: float
    window: Window = field(default_factory=Window)


@dataclass(frozen=True)
class DropFault:
    """Frames of ``kinds`` dropped with probability ``frame_rate`` inside ``window``."""

    frame_rate: float
    kinds: frozenset[str] = frozenset({"samples"})
    window: Window = field(default_factory=Window)


@dataclass(frozen=True)
class StallFault:
    """No output for ``duration_ms`` (ms, wall clock) from scenario time ``at_s``."""

    at_s: float
    duration_ms: float
    buffered: bool = False


@dataclass(frozen=True)
class DisconnectFault:
    """Close the pty at ``at_s``; reopen a new one ``reconnect_after_s`` (s, wall clock) later."""

    at_s: float
    reconnect_after_s: float | None = None


@dataclass(frozen=True)
class RebootFault:
    """Reset the board at ``at_s``; ``resume`` restarts streaming at the old rate unasked."""

    at_s: float
    resume: bool = False


@dataclass(frozen=True)
class GarbageFault:
    """``n_bytes`` random bytes on the line at scenario time ``at_s``."""

    at_s: float
    n_bytes: int


@dataclass(frozen=True)
class StuckFault:
    """Channel ``channel`` reads a constant from scenario time ``at_s`` to ``until_s`` (s; None:
    for good): ``value_mv`` (mV) or, when None, what it read at ``at_s``."""

    channel: int
    at_s: float
    until_s: float | None = None
    value_mv: float | None = None

    def active(self, t_s: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Where scenario time(s) ``t_s`` (s) lie in the fault's window."""
        on = t_s >= self.at_s
        return on if self.until_s is None else on & (t_s < self.until_s)


@dataclass(frozen=True)
class Occlusion:
    """No signal from the object on ``channels`` during ``window`` (scenario time, s)."""

    channels: tuple[int, ...]
    window: Window


@dataclass(frozen=True)
class FaultsConfig:
    """The parsed ``faults:`` section; the default injects nothing."""

    seed: int | None = None
    corrupt: tuple[CorruptFault, ...] = ()
    drop: DropFault | None = None
    stalls: tuple[StallFault, ...] = ()
    disconnects: tuple[DisconnectFault, ...] = ()
    reboots: tuple[RebootFault, ...] = ()
    garbage_at_boot_bytes: int = 0
    garbage: tuple[GarbageFault, ...] = ()
    stuck: tuple[StuckFault, ...] = ()
    ambient_steps: tuple[AmbientStep, ...] = ()
    occlusions: tuple[Occlusion, ...] = ()

    @property
    def any(self) -> bool:
        return bool(self.corrupt or self.drop or self.stalls or self.disconnects or self.reboots
                    or self.garbage_at_boot_bytes or self.garbage or self.stuck
                    or self.ambient_steps or self.occlusions)

    def channels(self) -> list[tuple[str, int]]:
        """Every channel index the section names, with its key path (for checks against the
        board's channel count)."""
        out = [(f"faults.stuck[{i}].channel", f.channel) for i, f in enumerate(self.stuck)]
        for i, a in enumerate(self.ambient_steps):
            out += [(f"faults.ambient_steps[{i}].channels", c) for c in a.channels or ()]
        for i, o in enumerate(self.occlusions):
            out += [(f"faults.occlusions[{i}].channels", c) for c in o.channels]
        return out


# -- parsing --------------------------------------------------------------------------------------


def parse_faults(node: Node) -> FaultsConfig:
    """Parse the ``faults:`` section; ``{}`` or null gives no faults.

    :raises ConfigError: naming the file, the key path and the expectation.
    """
    if node.value is None:
        return FaultsConfig()
    f = node.mapping(optional=("seed", "corrupt", "drop", "stalls", "disconnects", "reboots",
                               "garbage_at_boot_bytes", "garbage", "stuck", "ambient_steps",
                               "occlusions"))
    kw: dict[str, object] = {}
    if (n := f.opt("seed")) is not None:
        kw["seed"] = n.as_int(lo=0)
    if (n := f.opt("corrupt")) is not None:
        items = n.sequence() if isinstance(n.value, list) else [n]
        kw["corrupt"] = tuple(_corrupt(it) for it in items)
    if (n := f.opt("drop")) is not None:
        df = n.mapping(required=("frame_rate",), optional=("types", "from_s", "until_s"))
        kinds: frozenset[str] = frozenset({"samples"})
        if (tn := df.opt("types")) is not None:
            names = [it.as_str(choices=_TYPES_CHOICES) for it in tn.sequence(min_len=1)]
            kinds = frozenset(FRAME_KINDS) if "all" in names else frozenset(names)
        kw["drop"] = DropFault(
            frame_rate=df.get("frame_rate").as_float(lo=0.0, hi=1.0, unit="probability per frame"),
            kinds=kinds, window=_window(df))
    if (n := f.opt("stalls")) is not None:
        out = []
        for it in n.sequence():
            sf = it.mapping(required=("at_s", "duration_ms"), optional=("buffered",))
            out.append(StallFault(
                at_s=_at(sf), duration_ms=sf.get("duration_ms").as_float(lo=0.0, hi=600_000.0, unit="ms"),
                buffered=sf.get("buffered").as_bool() if sf.opt("buffered") is not None else False))
        kw["stalls"] = tuple(sorted(out, key=lambda s: s.at_s))
    if (n := f.opt("disconnects")) is not None:
        outd = []
        for it in n.sequence():
            df2 = it.mapping(required=("at_s",), optional=("reconnect_after_s",))
            rn = df2.opt("reconnect_after_s")
            outd.append(DisconnectFault(
                at_s=_at(df2),
                reconnect_after_s=None if rn is None else rn.as_float(lo=0.0, hi=3600.0, unit="s")))
        kw["disconnects"] = tuple(sorted(outd, key=lambda s: s.at_s))
    if (n := f.opt("reboots")) is not None:
        outr = []
        for it in n.sequence():
            rf = it.mapping(required=("at_s",), optional=("resume",))
            outr.append(RebootFault(
                at_s=_at(rf), resume=rf.get("resume").as_bool() if rf.opt("resume") is not None else False))
        kw["reboots"] = tuple(sorted(outr, key=lambda s: s.at_s))
    if (n := f.opt("garbage_at_boot_bytes")) is not None:
        kw["garbage_at_boot_bytes"] = n.as_int(lo=0, hi=1 << 20)
    if (n := f.opt("garbage")) is not None:
        outg = []
        for it in n.sequence():
            gf = it.mapping(required=("at_s", "bytes"))
            outg.append(GarbageFault(at_s=_at(gf), n_bytes=gf.get("bytes").as_int(lo=1, hi=1 << 20)))
        kw["garbage"] = tuple(sorted(outg, key=lambda g: g.at_s))
    if (n := f.opt("stuck")) is not None:
        kw["stuck"] = tuple(_stuck(it) for it in n.sequence())
    if (n := f.opt("ambient_steps")) is not None:
        outa = []
        for it in n.sequence():
            af = it.mapping(required=("at_s", "ambient_mv"), optional=("channels",))
            outa.append(AmbientStep(
                at_s=_at(af), ambient_mv=af.get("ambient_mv").as_float(lo=0.0, hi=1e6, unit="mV"),
                channels=_channels(af.get("channels")) if af.opt("channels") is not None else None))
        kw["ambient_steps"] = tuple(sorted(outa, key=lambda a: a.at_s))
    if (n := f.opt("occlusions")) is not None:
        outo = []
        for it in n.sequence():
            of = it.mapping(required=("channels", "from_s", "until_s"))
            outo.append(Occlusion(channels=_channels(of.get("channels")), window=_window(of)))
        kw["occlusions"] = tuple(outo)
    return FaultsConfig(**kw)  # type: ignore[arg-type]


#: channel indices the protocol can carry (SAMPLES' 16-bit channel mask)
MAX_CHANNEL = 15


def _channel(node: Node) -> int:
    return node.as_int(lo=0, hi=MAX_CHANNEL)


def _channels(node: Node) -> tuple[int, ...]:
    chans = tuple(_channel(it) for it in node.sequence(min_len=1))
    if len(set(chans)) != len(chans):
        raise node.error(f"expected distinct channel indices, got {list(chans)}")
    return chans


def _stuck(node: Node) -> StuckFault:
    sf = node.mapping(required=("channel", "at_s"), optional=("until_s", "value_mv"))
    at = _at(sf)
    until = None
    if (un := sf.opt("until_s")) is not None:
        until = un.as_float(lo=0.0, unit="s, scenario time")
        if until <= at:
            raise un.error(f"expected until_s > at_s ({at} s), got {until}")
    value = None
    if (vn := sf.opt("value_mv")) is not None:
        value = vn.as_float(lo=0.0, hi=1e6, unit="mV")
    return StuckFault(channel=_channel(sf.get("channel")), at_s=at, until_s=until, value_mv=value)


def _corrupt(node: Node) -> CorruptFault:
    cf = node.mapping(required=("byte_rate",), optional=("from_s", "until_s"))
    return CorruptFault(
        byte_rate=cf.get("byte_rate").as_float(lo=0.0, hi=1.0, unit="probability per byte"),
        window=_window(cf))


def _at(f: Fields) -> float:
    return f.get("at_s").as_float(lo=0.0, hi=1e6, unit="s, scenario time")


def _window(f: Fields) -> Window:
    lo = f.get("from_s").as_float(lo=0.0, unit="s") if f.opt("from_s") is not None else 0.0
    hi = None
    if (n := f.opt("until_s")) is not None:
        hi = n.as_float(lo=0.0, unit="s")
        if hi <= lo:
            raise n.error(f"expected until_s > from_s ({lo} s), got {hi}")
    return Window(lo, hi)


# -- injection ------------------------------------------------------------------------------------


@dataclass
class FaultCounters:
    """What the injector did (for tests and the simulator's exit summary)."""

    bytes_corrupted: int = 0
    frames_dropped: int = 0
    stalls: int = 0
    disconnects: int = 0
    reconnects: int = 0
    reboots: int = 0
    garbage_bytes: int = 0
    stuck_readings: int = 0


Event = StallFault | DisconnectFault | RebootFault | GarbageFault


class FaultInjector:
    """Applies a :class:`FaultsConfig`; stateful (which timed events fired), no I/O.

    :param cfg: the faults.
    :param rng: the fault RNG (independent of the electronics' noise, so adding a fault does not
        change the noise of a run).
    """

    def __init__(self, cfg: FaultsConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.counters = FaultCounters()
        events: list[Event] = [*cfg.stalls, *cfg.disconnects, *cfg.reboots, *cfg.garbage]
        self._events = sorted(events, key=lambda e: e.at_s)
        self._next = 0
        #: each stuck fault's frozen (count, gain index, flags), once its first conversion was taken
        self._held: dict[int, tuple[int, int, int]] = {}

    def next_event_s(self) -> float | None:
        """Scenario time of the next timed event not yet fired, s, or None."""
        return self._events[self._next].at_s if self._next < len(self._events) else None

    def due(self, t_s: float) -> list[Event]:
        """The timed events whose time has come at scenario time ``t_s`` (each returned once)."""
        out: list[Event] = []
        # The tolerance absorbs the rounding of (t0 + at_s) - t0, so an event the fast runner
        # advanced the clock exactly to does fire.
        while self._next < len(self._events) and self._events[self._next].at_s <= t_s + 1e-9:
            ev = self._events[self._next]
            self._next += 1
            out.append(ev)
            if isinstance(ev, StallFault):
                self.counters.stalls += 1
            elif isinstance(ev, DisconnectFault):
                self.counters.disconnects += 1
            elif isinstance(ev, RebootFault):
                self.counters.reboots += 1
            log.info("fault at t=%.3f s: %s", t_s, ev)
        return out

    def drop(self, kind: str, t_s: float) -> bool:
        """Whether to drop one frame of ``kind`` (one of :data:`FRAME_KINDS`) at ``t_s``."""
        d = self.cfg.drop
        if d is None or kind not in d.kinds or not d.window.contains(t_s) or d.frame_rate <= 0:
            return False
        if self.rng.random() < d.frame_rate:
            self.counters.frames_dropped += 1
            return True
        return False

    def corrupt(self, data: bytes, t_s: float) -> bytes:
        """``data`` with random bit flips at the configured per-byte rate (unchanged outside
        the window)."""
        c = next((c for c in self.cfg.corrupt if c.window.contains(t_s)), None)
        if c is None or c.byte_rate <= 0 or not data:
            return data
        n = self.rng.binomial(len(data), c.byte_rate)
        if n == 0:
            return data
        buf = bytearray(data)
        idx = self.rng.choice(len(buf), size=min(n, len(buf)), replace=False)
        masks = self.rng.integers(1, 256, size=idx.size)
        for i, m in zip(idx.tolist(), masks.tolist(), strict=True):
            buf[i] ^= m
        self.counters.bytes_corrupted += int(idx.size)
        return bytes(buf)

    def garbage(self, n: int | None = None) -> bytes:
        """``n`` random bytes, zeros included (default: the boot-time burst, possibly empty)."""
        if n is None:
            n = self.cfg.garbage_at_boot_bytes
        if n <= 0:
            return b""
        self.counters.garbage_bytes += n
        return self.rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()

    def stick(self, counts: NDArray[np.int64], gain_idx: NDArray[np.int64],
              flags: NDArray[np.int64], t_s: NDArray[np.float64], elec: ElectronicsConfig) -> None:
        """Freeze the stuck channels of a batch of conversions, in place.

        ``counts``, ``gain_idx``, ``flags`` and the conversion times ``t_s`` (scenario time, s)
        have shape (n, m), frames in order. A frozen channel repeats one reading: count, gain
        and flags (see the module docstring for which).
        """
        for i, f in enumerate(self.cfg.stuck):
            ch = f.channel
            if ch >= counts.shape[1]:
                continue
            on = f.active(t_s[:, ch])
            if not on.any():
                continue
            held = self._held.get(i)
            if held is None:
                k = int(np.argmax(on))
                g = int(gain_idx[k, ch])
                if f.value_mv is None:
                    c = int(counts[k, ch])
                else:
                    c = int(np.clip(round(f.value_mv * elec.gains[g] / elec.full_scale_mv
                                          * (1 << elec.adc_bits)), 0, elec.max_count))
                fl = int(flags[k, ch]) if f.value_mv is None else 0
                held = self._held[i] = (c, g, fl)
                log.info("fault at t=%.3f s: channel %d stuck at count %d (gain index %d)",
                         float(t_s[k, ch]), ch, c, g)
            counts[on, ch] = held[0]
            gain_idx[on, ch] = held[1]
            flags[on, ch] = held[2]
            self.counters.stuck_readings += int(on.sum())
