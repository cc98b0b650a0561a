"""The scenario: one TOML file, loaded into one typed config, validated before start.

A scenario describes a whole teleoperation run; both station processes load the same
file (each uses its part). Its tables and keys, with units and defaults (the defaults
*are* the thesis's Sec. 4.6 simulation: variable 20-200 ms delay each way, wall at
0.1 m, Ke = 6000 N/m)::

    [scenario]
    name = "sec4.6"          # free text, recorded in the logs
    duration = 10.0          # simulated/real run length [s]
    seed = 1                 # seeds every random model of the run
    clock = "lockstep"       # "lockstep" (deterministic) | "realtime" (wall clock)
    dof = 1                  # Cartesian degrees of freedom, 1..3
    allow_unstable = false   # let a tuning that fails the Llewellyn check start
    rt_priority = 10         # real time: SCHED_FIFO priority of the loops where allowed
                             # (CAP_SYS_NICE; a warning otherwise); 0: normal scheduling

    [impedance]              # the tuning of (4.5) and (4.10), shared by both stations
    Mm = 0.2   # master mass [kg]          Dm = 20.0  # master damping [Ns/m]
    Km = 0.0   # master stiffness [N/m]    Ms = 0.2   # slave mass [kg]
    Ds = 6.0   # slave damping [Ns/m]      Ks = 40.0  # slave stiffness [N/m]
    kp = 1.0   # position scaling          kf = 1.0   # force scaling

    [scheme]                 # stability scheme, chosen at the channel
    name = "llewellyn"       # none | llewellyn | tdp (see teleop.channel.schemes)
    # the scheme's own keys follow, e.g. tau = 0.0189 for llewellyn

    [master]
    kind = "ideal"           # station kind (registry in teleop.master.station):
                             # "ideal" | "arm" (MPSMC-driven 7-DoF arm in MuJoCo)
    rate = 1000              # control rate [Hz] (kind "arm": default 250)
    substep = 1e-4           # plant integration step [s], divides 1/rate ("arm": 5e-4)
    max_force = 0.0          # haptic device limit: the rendered force is clamped to it [N]
                             # (0: derived, 20 N here; teleop.common.scenario.safety)
    # [master.options]       # station-kind specific keys (teleop.common.stations.arm)
    # [master.assist]        # intent estimation and assistance at the master (chapter 6,
                             # AssistanceConfig below, teleop.master.assist): goals = the
                             # G1..G3 in the slave workspace [m]; off without goals
    # [[slave.fixtures]]     # virtual fixtures of the "position" slave (chapter 2,
                             # teleop.common.control.fixtures)
    [master.operator]        # operator: position regulator with grip impedance
    stiffness = 300.0        # K_h [N/m]
    damping = 10.0           # D_h [Ns/m]
    mass = 0.0               # M_h, hand mass added to the master [kg]
    script = "press"         # "press": approach, press into the wall, hold, release
    depth = 0.1              # how far past the wall the reference goes [m]
    # or: waypoints = [[t, x0, (x1, x2)], ...] minimum-jerk between rows

    [slave]
    kind = "ideal"
    rate = 250
    substep = 5e-5           # fine enough for Ke = 6e5 against Ms = 0.2 (275 Hz)
    max_force = 0.0          # contact-force limit: above it the slave yields [N] (0: derived, 15 N)
    [slave.environment]
    kind = "wall"            # "wall" | "none"
    position = 0.1           # x_e [m]
    axis = 0                 # wall normal axis
    stiffness = 6000.0       # Ke [N/m]
    damping = 50.0           # De of (3.81) [Ns/m^2]

    [channel.master_to_slave]          # and [channel.slave_to_master]
    delay = { kind = "variable", d_min = 0.02, d_max = 0.2 }   # teleop.channel.delay
    loss = { kind = "none" }                                   # teleop.channel.loss

    [watchdog]
    timeout_periods = 10     # silence, in periods of the peer, that trips it
    hold_damping = 20.0      # extra slave damping while holding [Ns/m]
    fade_time = 0.1          # master feedback fade to zero [s]
    resume_time = 0.05       # blend back once messages return [s]

    [limits]                 # the safety envelope (teleop.common.scenario.safety); 0 = derived
    workspace = 0.0          # half-width of the box around the start pose [m] (0.35)
    velocity = 0.0           # speed limit of received states and jumps [m/s] (3.5)
    force = 0.0              # bound of received forces [N] (10 x the larger max_force)
    clock_skew = 0.02        # how far a stamp may lead the receiver's clock [s] (>= the offset uncertainty)
    max_latency = 1.0        # oldest packet accepted, behind the receiver's clock [s]

    [transport]
    key_prefix = "teleop/default"
    mode = "peer"            # "peer" | "client" (through a router)
    master_listen = ["tcp/127.0.0.1:7447"] # endpoints the master listens on
    master_connect = []                    # endpoints the master connects to
    slave_listen = []
    slave_connect = ["tcp/127.0.0.1:7447"] # the slave connects to the master
    zenoh_config = ""        # a Zenoh JSON5 file replacing the embedded peer config
    lockstep_timeout = 10.0  # wall time a lockstep step waits for its peer [s]
    startup_timeout = 30.0   # wall time to find the peer [s]
    # [transport.tls]        # the authenticated profile (teleop.channel.security):
    # ca = "certs/ca.pem"    # mutual TLS + access control on certificate names; every
    #                        # endpoint is then tls/HOST:PORT. master_cert, master_key,
    #                        # slave_cert, slave_key default to ROLE.pem/ROLE.key beside ca

    [log]
    chunk_size = 262144      # MCAP chunk [bytes] (each closed chunk keeps an index entry
                             # in memory until the footer: few, large chunks keep it flat)
    flush_interval = 0.5     # realtime runs: a chunk at least this often [s]
    writer = "auto"          # who writes the chunks: "process", "thread", "inline"; auto:
                             # a writer process in real time, in line in lockstep

Every number has a lower and an upper bound (the field's metadata; see each
dataclass). Every mistake (unknown key, wrong type, out-of-range value, rates that do
not divide, missing files, a file that is not UTF-8 TOML or nests too deep) raises one
:class:`~teleop.common.errors.ConfigError` naming the dotted key or the file, before
any process starts anything.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from teleop.common.errors import ConfigError
from teleop.common.validate import boolean, number

__all__ = [
    "AssistanceConfig",
    "ChannelConfig",
    "DirectionConfig",
    "EnvironmentConfig",
    "ImpedanceConfig",
    "LimitsConfig",
    "LogConfig",
    "OperatorConfig",
    "Scenario",
    "ScenarioInfo",
    "StationConfig",
    "TlsConfig",
    "TransportConfig",
    "WatchdogConfig",
    "parse_override",
    "parse_scenario",
    "read_scenario",
]


def _f(default: Any, *, lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, doc: str = "") -> Any:
    """A float field with its range, checked by the loader."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc})


@dataclass(frozen=True)
class ScenarioInfo:
    """``[scenario]``: what runs, how long, on which clock."""

    name: str = "sec4.6"
    duration: float = _f(10.0, lo=1e-3, hi=1e6, doc="run length [s]")
    seed: int = field(default=1, metadata={"lo": 0, "hi": 2**63 - 1})
    clock: Literal["lockstep", "realtime"] = "lockstep"
    dof: int = field(default=1, metadata={"lo": 1, "hi": 3})
    allow_unstable: bool = False
    #: real time: ``SCHED_FIFO`` priority of each station's loop thread where the OS
    #: allows it (its log's sender thread one below); 0: normal scheduling
    rt_priority: int = field(default=10, metadata={"lo": 0, "hi": 98})


@dataclass(frozen=True)
class ImpedanceConfig:
    """``[impedance]``: desired master (4.5) and slave (4.10) impedances and scalings."""

    Mm: float = _f(0.2, lo=1e-6, hi=1e4, doc="master mass [kg]")
    Dm: float = _f(20.0, lo=1e-6, hi=1e6, doc="master damping [Ns/m]")
    Km: float = _f(0.0, lo=0.0, hi=1e7, doc="master stiffness [N/m]")
    Ms: float = _f(0.2, lo=1e-6, hi=1e4, doc="slave mass [kg]")
    Ds: float = _f(6.0, lo=1e-6, hi=1e6, doc="slave damping [Ns/m]")
    Ks: float = _f(40.0, lo=0.0, hi=1e7, doc="slave stiffness [N/m]")
    kp: float = _f(1.0, lo=1e-3, hi=1e3, doc="position scaling")
    kf: float = _f(1.0, lo=1e-3, hi=1e3, doc="force scaling")


@dataclass(frozen=True)
class OperatorConfig:
    """``[master.operator]``: the operator as a position regulator with grip impedance.

    ``F_h = K_h (x_r - x_m) + D_h (x_r' - x_m') - M_h x_m''`` with ``x_r(t)`` the
    scripted reference (thesis Sec. 4.6 models the user as a position regulator).
    """

    stiffness: float = _f(300.0, lo=0.0, hi=1e6, doc="K_h [N/m]")
    damping: float = _f(10.0, lo=0.0, hi=1e5, doc="D_h [Ns/m]")
    mass: float = _f(0.0, lo=0.0, hi=1e3, doc="M_h [kg]")
    script: Literal["press", "waypoints", "free"] = "press"
    depth: float = _f(0.1, lo=0.0, hi=10.0, doc="reference past the wall while pressing [m]")
    approach_time: float = _f(1.5, lo=1e-3, hi=1e6, doc="[s]")
    hold_time: float = _f(5.0, lo=0.0, hi=1e6, doc="[s]")
    release_time: float = _f(1.5, lo=1e-3, hi=1e6, doc="[s]")
    start_delay: float = _f(0.5, lo=0.0, hi=1e6, doc="rest before moving [s]")
    #: rows ``[t, x0, (x1, x2)]``: times in [0, 1e6] s, positions within 10 m (POSITION_BOUND)
    waypoints: tuple[tuple[float, ...], ...] = field(default=(), metadata={"lo": -1e6, "hi": 1e6})
    #: ``"live"``: the reference comes from a Foxglove client (needs ``--live``), else the script
    source: Literal["script", "live"] = "script"


@dataclass(frozen=True)
class EnvironmentConfig:
    """``[slave.environment]``: a unilateral wall with the contact law (3.81)."""

    kind: Literal["wall", "none"] = "wall"
    position: float = _f(0.1, lo=-10.0, hi=10.0, doc="x_e [m]")
    axis: int = field(default=0, metadata={"lo": 0, "hi": 2})
    stiffness: float = _f(6000.0, lo=0.0, hi=1e8, doc="Ke [N/m]")
    damping: float = _f(50.0, lo=0.0, hi=1e6, doc="De [Ns/m^2] (force De * delta * delta')")


@dataclass(frozen=True)
class AssistanceConfig:
    """``[master.assist]``: the operator's intent estimated from the master's motion and the
    assistance (6.9)-(6.13) rendered by the master (thesis Sec. 6.3 at a teleoperation
    master; :mod:`teleop.master.assist`). Off while ``goals`` is empty; ``enabled = false``
    runs and logs the networks but renders nothing (the comparison run).

    ``goals`` are G1..G3 in the slave workspace [m] (the slave's positions are k_p times
    the master's, (4.12)); the networks' unit cube is mapped onto that workspace by the
    scale and offset that fit the networks' own goals to them best (at most
    ``goal_tolerance`` off, else a ConfigError).
    """

    enabled: bool = True
    #: G1..G3 in the slave workspace [m], three rows of three
    goals: tuple[tuple[float, ...], ...] = field(default=(), metadata={"lo": -10.0, "hi": 10.0})
    goal_tolerance: float = _f(0.01, lo=0.0, hi=1.0, doc="largest misfit of a goal to the networks' layout [m]")
    threshold: float = _f(0.6, lo=0.0, lo_open=True, hi=1.0, doc="least probability of the best goal for (6.10)")
    slope: float = _f(3.0, lo=1e-6, hi=1e4, doc="k of the logistic (6.11) [1/s]")
    network_rate: float = _f(5.0, lo=0.01, hi=1000.0, doc="rate of the networks [Hz]; divides the master rate")
    latency: int = field(default=10, metadata={"lo": 0, "hi": 1_000_000})  #: lockstep: ticks to an estimate
    classifier: Literal["lstm", "srn"] = "lstm"
    models: str = ""  #: folder of trained models ("": the shipped ones), relative to the scenario
    #: where the networks run off the control thread: a thread, or a process of their own
    #: (which does not share the interpreter lock with the 1 kHz loop)
    worker: Literal["thread", "process"] = "thread"
    max_force: float = _f(10.0, lo=0.0, hi=1e4, doc="bound of the assistance force [N]")
    accel_limit: float = _f(5.0, lo=1e-3, hi=1e4, doc="rate limit of the assistance velocity [m/s^2]")
    rest_speed: float = _f(0.01, lo=0.0, hi=100.0, doc="below it the master is at rest [m/s, slave units]")

    @property
    def active(self) -> bool:
        """The networks run (``goals`` given); they assist only if also ``enabled``."""
        return bool(self.goals)


@dataclass(frozen=True)
class StationConfig:
    """``[master]`` / ``[slave]``: station kind, control rate and plant sub-step."""

    kind: str = "ideal"
    rate: int = field(default=1000, metadata={"lo": 1, "hi": 100000})
    substep: float = _f(1e-4, lo=1e-7, hi=1.0, doc="plant integration step [s]")
    max_force: float = _f(0.0, lo=0.0, hi=1e6,
                          doc="master: rendered-force limit; slave: contact-force limit [N] (0: derived)")
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    #: station-kind specific options (the ``arm`` kind reads its own keys here)
    options: Mapping[str, Any] = field(default_factory=dict)
    #: virtual fixtures (``[[slave.fixtures]]``, read by the ``position`` slave; see
    #: :mod:`teleop.common.control.fixtures`)
    fixtures: tuple[Mapping[str, Any], ...] = ()
    #: ``[master.assist]``: intent-based assistance at the master (chapter 6)
    assist: AssistanceConfig = field(default_factory=AssistanceConfig)

    @property
    def period_ns(self) -> int:
        """Control period [ns]."""
        return 1_000_000_000 // self.rate

    @property
    def substeps(self) -> int:
        """Plant sub-steps per control period."""
        return round(1.0 / (self.rate * self.substep))


@dataclass(frozen=True)
class DirectionConfig:
    """``[channel.master_to_slave]`` / ``[channel.slave_to_master]``: raw model tables.

    The tables are validated by building the models in :func:`scenario_from_dict`.
    """

    delay: Mapping[str, Any] = field(
        default_factory=lambda: {"kind": "variable", "d_min": 0.02, "d_max": 0.2}
    )
    loss: Mapping[str, Any] = field(default_factory=lambda: {"kind": "none"})


@dataclass(frozen=True)
class ChannelConfig:
    """``[channel]``: one delay and one loss model per direction."""

    master_to_slave: DirectionConfig = field(default_factory=DirectionConfig)
    slave_to_master: DirectionConfig = field(default_factory=DirectionConfig)


@dataclass(frozen=True)
class WatchdogConfig:
    """``[watchdog]``: what each station does when its peer falls silent."""

    timeout_periods: float = _f(10.0, lo=1.0, hi=1e6, doc="peer periods of silence that trip it")
    hold_damping: float = _f(20.0, lo=0.0, hi=1e6, doc="[Ns/m]")
    fade_time: float = _f(0.1, lo=1e-4, hi=1e4, doc="[s]")
    resume_time: float = _f(0.05, lo=1e-4, hi=1e4, doc="[s]")


@dataclass(frozen=True)
class LimitsConfig:
    """``[limits]``: the safety envelope (0 = derived, see :mod:`teleop.common.scenario.safety`)."""

    workspace: float = _f(0.0, lo=0.0, hi=100.0, doc="half-width of the box around the start pose [m]")
    velocity: float = _f(0.0, lo=0.0, hi=1000.0, doc="[m/s]")
    force: float = _f(0.0, lo=0.0, hi=1e6, doc="[N]")
    clock_skew: float = _f(0.02, lo=0.0, hi=60.0, doc="how far a stamp may lead the receiver's clock [s]")
    max_latency: float = _f(1.0, lo=0.0, lo_open=True, hi=60.0, doc="[s]")


@dataclass(frozen=True)
class TlsConfig:
    """``[transport.tls]``: certificate files of the authenticated profile
    (:mod:`teleop.channel.security`), relative to the scenario file.

    Each station reads only its own pair: a ``ROLE_cert``/``ROLE_key`` left empty is
    ``ROLE.pem``/``ROLE.key`` beside ``ca`` (what ``teleop certs DIR`` writes).
    """

    ca: str = ""
    master_cert: str = ""
    master_key: str = ""
    slave_cert: str = ""
    slave_key: str = ""

    @property
    def enabled(self) -> bool:
        return bool(self.ca)


@dataclass(frozen=True)
class TransportConfig:
    """``[transport]``: the Zenoh session of each station."""

    key_prefix: str = "teleop/default"
    master_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    master_connect: tuple[str, ...] = ()
    slave_listen: tuple[str, ...] = ()
    slave_connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    mode: Literal["peer", "client"] = "peer"
    zenoh_config: str = ""
    lockstep_timeout: float = _f(10.0, lo=1e-3, hi=3600.0, doc="[s]")
    startup_timeout: float = _f(30.0, lo=1e-3, hi=86400.0, doc="[s]")
    #: the authenticated profile (mutual TLS and access control); off when ``ca`` is ""
    tls: TlsConfig = field(default_factory=lambda: TlsConfig())


@dataclass(frozen=True)
class LogConfig:
    """``[log]``: MCAP chunking, and where the station's chunks are written.

    ``writer``: ``"process"`` finishes, compresses and writes the chunks in a writer
    process (:mod:`teleop.common.runtime.mcapsink`), ``"thread"`` on a writer thread,
    ``"inline"`` on the control thread; ``"auto"``: a writer process in real time, in
    line in lockstep (stepping back to back, nothing waits for a chunk there).
    """

    chunk_size: int = field(default=1 << 18, metadata={"lo": 1024, "hi": 1 << 26})
    flush_interval: float = _f(0.5, lo=1e-3, hi=3600.0, doc="[s]")
    writer: Literal["auto", "process", "thread", "inline"] = "auto"


@dataclass(frozen=True)
class Scenario:
    """A whole run: every table of the scenario file, typed and validated.

    Attributes:
        source: the TOML text the scenario was loaded from ("" for defaults).
        base_dir: directory that relative paths (trace files) are taken from.
    """

    scenario: ScenarioInfo = field(default_factory=ScenarioInfo)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    scheme: Mapping[str, Any] = field(default_factory=lambda: {"name": "llewellyn", "tau": 0.0189})
    master: StationConfig = field(default_factory=lambda: StationConfig(rate=1000, substep=1e-4))
    slave: StationConfig = field(default_factory=lambda: StationConfig(rate=250, substep=5e-5))
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    log: LogConfig = field(default_factory=LogConfig)
    source: str = field(default="", compare=False)
    base_dir: str = field(default=".", compare=False)

    def replace(self, **changes: Any) -> Scenario:
        """Copy with top-level tables replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The resolved scenario as plain data (for logs and summaries)."""
        d = dataclasses.asdict(self)
        d.pop("source")
        d.pop("base_dir")
        return json.loads(json.dumps(d, default=_jsonable))

    def to_json(self) -> str:
        """:meth:`to_dict` as canonical JSON (sorted keys)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @property
    def scheme_name(self) -> str:
        """Name of the stability scheme."""
        return str(self.scheme["name"])


def _jsonable(o: Any) -> Any:
    if isinstance(o, Mapping):
        return dict(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not serialisable: {o!r}")


# ---------------------------------------------------------------------------------------
# Generic, type-driven loading of the dataclasses above.

_RAW_TABLES = {"scheme", "options", "delay", "loss"}


def _check_value(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    """Checks one value against its annotated type and range; returns it converted."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key)
    if tp is float:
        return number(value, key, lo=meta.get("lo"), hi=meta.get("hi"),
                      lo_open=bool(meta.get("lo_open")))
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(key, f"must be an integer, got {type(value).__name__} {value!r}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ConfigError(key, f"must be in [{lo}, {hi}], got {value}")
        return int(value)
    if tp is bool:
        return boolean(value, key)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {type(value).__name__} {value!r}")
        return value
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(key, f"unknown value {value!r}; known: {', '.join(map(str, choices))}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"must be an array, got {type(value).__name__} {value!r}")
        inner = args[0]
        return tuple(_check_value(inner, v, f"{key}[{i}]", meta) for i, v in enumerate(value))
    if origin in (Mapping, dict) or tp is Mapping:
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"must be a table, got {type(value).__name__}")
        return dict(value)
    raise TypeError(f"config loader cannot check type {tp!r} at {key}")  # programming error


def _build(cls: type, table: Any, key: str) -> Any:
    """Builds dataclass ``cls`` from a TOML table, naming the dotted key of any error."""
    if not isinstance(table, Mapping):
        raise ConfigError(key, f"must be a table, got {type(table).__name__} {table!r}")
    hints = typing.get_type_hints(cls)
    # the scenario's own "source" and "base_dir" (compare=False) are not TOML keys
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.compare}
    for name in table:
        if name not in fields:
            where = key or "top level"
            raise ConfigError(
                f"{key}.{name}" if key else name,
                f"unknown key in {where}; known: {', '.join(sorted(fields))}",
            )
    kwargs = {}
    for name, value in table.items():
        sub = f"{key}.{name}" if key else name
        kwargs[name] = _check_value(hints[name], value, sub, fields[name].metadata)
    return cls(**kwargs)


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) and k not in _RAW_TABLES:
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


_STATION_DEFAULTS = {
    "master": {"rate": 1000, "substep": 1e-4},
    "slave": {"rate": 250, "substep": 5e-5},
}
#: station kinds with their own defaults: the MuJoCo arm runs at the thesis's
#: T_s = 4 ms (Sec. 4.7) with a 0.5 ms physics step, for both roles
_KIND_DEFAULTS = {"arm": {"rate": 250, "substep": 5e-4}, "position": {"rate": 250, "substep": 1e-3}}


def parse_scenario(data: Mapping[str, Any], *, source: str = "",
                   base_dir: str | Path = ".") -> Scenario:
    """Builds a :class:`Scenario` from parsed TOML and checks its structure.

    Besides types and ranges this checks what spans tables: every sub-step divides
    its control period, periods are whole microseconds, waypoints fit the dof. What
    only the channel knows (delay and loss models, the scheme and its tuning) is
    checked by :func:`teleop.common.runtime.scenario.scenario_from_dict`, which is
    what a station loads; this layer imports nothing above it.

    Raises:
        ConfigError: naming the dotted key of the first problem.
    """
    data = dict(data)
    for role, defaults in _STATION_DEFAULTS.items():
        table = data.get(role, {})
        if not isinstance(table, Mapping):
            raise ConfigError(role, f"must be a table, got {type(table).__name__}")
        kind = table.get("kind")
        data[role] = _merge(_KIND_DEFAULTS.get(kind, defaults) if isinstance(kind, str) else defaults, table)
    scheme = data.get("scheme")
    if isinstance(scheme, Mapping) and "name" not in scheme:
        # keys without a name refine the default scheme (``--set scheme.tau=0.02``)
        data["scheme"] = {**Scenario().scheme, **scheme}
    sc = _build(Scenario, data, "")
    sc = dataclasses.replace(sc, source=source, base_dir=str(base_dir))
    _cross_checks(sc)
    return sc


#: most plant sub-steps per control period (a finer step only burns time)
MAX_SUBSTEPS = 100_000


#: largest coordinate a scenario may name [m] (wall, press depth, waypoints); the
#: safety envelope (:mod:`teleop.common.scenario.safety`) is derived inside it
POSITION_BOUND = 10.0


def _cross_checks(sc: Scenario) -> None:
    for role in ("master", "slave"):
        st: StationConfig = getattr(sc, role)
        if 1_000_000 % st.rate != 0:
            raise ConfigError(f"{role}.rate", f"{st.rate} Hz is not a whole number of microseconds")
        n = 1.0 / (st.rate * st.substep)
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ConfigError(
                f"{role}.substep",
                f"{st.substep:g} s does not divide the control period {1.0 / st.rate:g} s",
            )
        if round(n) > MAX_SUBSTEPS:
            raise ConfigError(f"{role}.substep", f"{round(n)} sub-steps per period (at most {MAX_SUBSTEPS})")
        if sc.scenario.duration < 1.0 / st.rate:
            raise ConfigError("scenario.duration",
                              f"{sc.scenario.duration:g} s is shorter than one {role} period {1.0 / st.rate:g} s")
    lim = POSITION_BOUND
    env = sc.slave.environment
    if abs(env.position) > lim:
        raise ConfigError("slave.environment.position",
                          f"|{env.position:g}| m is beyond the {lim:g} m any scenario coordinate may reach")
    if env.kind == "wall" and sc.master.operator.script == "press" \
            and abs(env.position) + sc.master.operator.depth > lim:
        raise ConfigError("master.operator.depth",
                          f"the reference wall + depth = {abs(env.position) + sc.master.operator.depth:g} m "
                          f"is beyond the {lim:g} m any scenario coordinate may reach")
    tc = sc.transport
    for name in ("master_listen", "master_connect", "slave_listen", "slave_connect"):
        for i, ep in enumerate(getattr(tc, name)):
            if tc.tls.enabled and not tc.zenoh_config and not ep.startswith("tls/"):
                raise ConfigError(f"transport.{name}[{i}]",
                                  f"{ep!r}: with [transport.tls] every endpoint is tls/HOST:PORT")
            if ep.startswith("tls/") and not tc.tls.enabled:
                raise ConfigError(f"transport.{name}[{i}]", f"{ep!r} needs [transport.tls] (ca, certificates)")
    if sc.slave.environment.kind == "wall" and sc.slave.environment.axis >= sc.scenario.dof:
        raise ConfigError("slave.environment.axis",
                          f"axis {sc.slave.environment.axis} >= dof {sc.scenario.dof}")
    _assist_checks(sc)
    op = sc.master.operator
    if op.script == "waypoints":
        if len(op.waypoints) < 1:
            raise ConfigError("master.operator.waypoints", "script 'waypoints' needs rows")
        prev = -1.0
        for i, row in enumerate(op.waypoints):
            if len(row) != 1 + sc.scenario.dof:
                raise ConfigError(f"master.operator.waypoints[{i}]",
                                  f"needs 1 + dof = {1 + sc.scenario.dof} numbers, got {len(row)}")
            if row[0] <= prev:
                raise ConfigError(f"master.operator.waypoints[{i}]", "times must increase")
            if row[0] < 0.0:
                raise ConfigError(f"master.operator.waypoints[{i}][0]", f"time {row[0]:g} s is negative")
            for j, x in enumerate(row[1:], start=1):
                if abs(x) > lim:
                    raise ConfigError(f"master.operator.waypoints[{i}][{j}]",
                                      f"|{x:g}| m is beyond the {lim:g} m any scenario coordinate may reach")
            prev = row[0]


#: the master kinds that render ``[master.assist]`` (teleop.master.station, teleop.master.arm)
ASSIST_MASTERS = ("ideal", "arm")


def _assist_checks(sc: Scenario) -> None:
    """``[master.assist]`` across tables (the goals' fit to the networks is the station's)."""
    if sc.slave.assist != AssistanceConfig():
        raise ConfigError("slave.assist", "the intent-based assistance is at the master only ([master.assist])")
    a = sc.master.assist
    if not a.goals:
        if dataclasses.replace(a, enabled=True) != AssistanceConfig():
            raise ConfigError("master.assist.goals", "[master.assist] needs goals = [[x, y, z], ...] "
                                                     "(G1..G3 in the slave workspace [m])")
        return
    if len(a.goals) != 3:
        raise ConfigError("master.assist.goals", f"needs the 3 goals G1..G3 the networks know, got {len(a.goals)}")
    for i, g in enumerate(a.goals):
        if len(g) != 3:
            raise ConfigError(f"master.assist.goals[{i}]", f"needs x, y, z [m], got {len(g)} numbers")
    if sc.scenario.dof != 3:
        raise ConfigError("master.assist", f"needs scenario.dof = 3 (the networks see 3-D motion), got {sc.scenario.dof}")
    if sc.master.kind not in ASSIST_MASTERS:
        raise ConfigError("master.assist", f"only the {' and '.join(repr(k) for k in ASSIST_MASTERS)} masters render "
                                           f"the assistance, not {sc.master.kind!r}")
    ticks = sc.master.rate / a.network_rate
    if abs(ticks - round(ticks)) > 1e-9 or round(ticks) < 1:
        raise ConfigError("master.assist.network_rate",
                          f"{a.network_rate:g} Hz does not divide the master rate {sc.master.rate} Hz")
    if a.latency >= round(ticks):
        raise ConfigError("master.assist.latency",
                          f"{a.latency} ticks is not less than one network period ({round(ticks)} master ticks)")


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parses one ``--set a.b.c=VALUE`` override; VALUE is TOML (strings may be bare).

    Raises:
        ConfigError: malformed override.
    """
    if "=" not in text:
        raise ConfigError(text, "an override reads KEY=VALUE, e.g. slave.environment.stiffness=600")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(text, "empty key in override")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError:
        raise ConfigError(key, f"value nested too deep (at most {MAX_DEPTH} levels)") from None
    if _depth(value, MAX_DEPTH) > MAX_DEPTH:
        raise ConfigError(key, f"value nested too deep (at most {MAX_DEPTH} levels)")
    return key.split("."), value


def _apply_override(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(".".join(path), f"{part} is not a table")
        node = nxt
    node[path[-1]] = value


def read_scenario(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Reads a scenario file (or the defaults when ``path`` is None) plus overrides.

    Structural checks only (:func:`parse_scenario`); stations load scenarios with
    :func:`teleop.common.runtime.scenario.load_scenario`, which adds the channel's.

    Args:
        path: TOML scenario file; None for the built-in Sec. 4.6 defaults.
        overrides: ``KEY=VALUE`` strings applied on top (``scenario.seed=3``).

    Raises:
        ConfigError: unreadable file, TOML syntax error, or any invalid value.
    """
    data: dict[str, Any] = {}
    source = ""
    base_dir: Path = Path(".")
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(str(path), "scenario file not found")
        try:
            raw = p.read_bytes()
        except OSError as exc:
            raise ConfigError(str(path), f"cannot read: {exc.strerror or exc}") from exc
        if len(raw) > MAX_SCENARIO_BYTES:
            raise ConfigError(str(path), f"{len(raw)} bytes; a scenario is at most {MAX_SCENARIO_BYTES}")
        try:
            source = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(str(path), f"not UTF-8 text (byte {exc.start}): is it a scenario file?") from exc
        data = _parse_toml(source, str(path))
        base_dir = p.resolve().parent
    for text in overrides:
        keys, value = parse_override(text)
        _apply_override(data, keys, value)
    if overrides:
        source += "\n# overrides\n" + "\n".join(f"# {o}" for o in overrides) + "\n"
    return parse_scenario(data, source=source, base_dir=base_dir)


#: largest scenario file read [bytes] (a real one is a few kB; traces are separate files)
MAX_SCENARIO_BYTES = 1 << 20
#: deepest nesting of arrays and tables (waypoints are 2 deep; a table of tables 3)
MAX_DEPTH = 16


def _depth(v: Any, limit: int) -> int:
    """Nesting depth of a parsed TOML value, iteratively (no recursion to exhaust)."""
    stack = [(v, 0)]
    worst = 0
    while stack:
        x, d = stack.pop()
        worst = max(worst, d)
        if worst > limit:
            return worst
        if isinstance(x, Mapping):
            stack.extend((y, d + 1) for y in x.values())
        elif isinstance(x, (list, tuple)):
            stack.extend((y, d + 1) for y in x)
    return worst


def _parse_toml(text: str, where: str) -> dict[str, Any]:
    """``tomllib.loads`` with every failure turned into one ConfigError naming ``where``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(where, f"TOML syntax error: {exc}") from exc
    except RecursionError:
        raise ConfigError(where, f"nested too deep (at most {MAX_DEPTH} levels)") from None
    if _depth(data, MAX_DEPTH) > MAX_DEPTH:
        raise ConfigError(where, f"nested too deep (at most {MAX_DEPTH} levels)")
    return data

