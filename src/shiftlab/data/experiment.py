"""One measured (or simulated) gear shift: a time axis plus named channels with units.

Channels use the canonical column names of the file format (unit in the name), e.g.
``engine_speed_rpm``.  :meth:`Experiment.signals` converts them to the models'
normalized signals (the paper's overbar): speeds divided by ``Scales.speed_rpm``, torques
by ``Scales.torque_Nm``, clutch pressures converted to clutch torque by
``Scales.clutch_gain_Nm_per_bar`` and then divided by ``Scales.torque_Nm``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from shiftlab.errors import DataError, suggest

#: required canonical columns -> unit
REQUIRED_COLUMNS: dict[str, str] = {
    "time_s": "s",
    "engine_speed_rpm": "rpm",
    "turbine_speed_rpm": "rpm",
    "propshaft_speed_rpm": "rpm",
    "propshaft_torque_Nm": "N*m",
    "engine_torque_Nm": "N*m",
    "offgoing_pressure_bar": "bar",
    "oncoming_pressure_bar": "bar",
}
#: optional canonical columns -> unit
OPTIONAL_COLUMNS: dict[str, str] = {
    "engine_torque_request_Nm": "N*m",
    "offgoing_pressure_cmd_bar": "bar",
    "oncoming_pressure_cmd_bar": "bar",
    "vehicle_speed_kmh": "km/h",
    "gear": "-",
}
CANONICAL_COLUMNS: dict[str, str] = {**REQUIRED_COLUMNS, **OPTIONAL_COLUMNS}


@dataclass(frozen=True)
class Scales:
    """Normalization scales (the paper's overbar), kept explicit and saved with results.

    speed_rpm: engine-speed scale [rpm]; torque_Nm: propshaft-torque scale [N*m];
    clutch_gain_Nm_per_bar: clutch torque per bar of pressure [N*m/bar], used to turn
    clutch pressures into the clutch-torque inputs of eq. (4).
    """

    speed_rpm: float = 5000.0
    torque_Nm: float = 500.0
    clutch_gain_Nm_per_bar: float = 45.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Scales:
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            k = sorted(unknown)[0]
            raise DataError(f"unknown scale `{k}`{suggest(k, cls.__dataclass_fields__)}")
        return cls(**{k: float(v) for k, v in d.items()})


#: model signal name -> (canonical column, kind) with kind in speed / torque / pressure
SIGNAL_SOURCES: dict[str, tuple[str, str]] = {
    "engine_speed": ("engine_speed_rpm", "speed"),
    "turbine_speed": ("turbine_speed_rpm", "speed"),
    "propshaft_speed": ("propshaft_speed_rpm", "speed"),
    "propshaft_torque": ("propshaft_torque_Nm", "torque"),
    "engine_torque": ("engine_torque_Nm", "torque"),
    "offgoing_clutch": ("offgoing_pressure_bar", "pressure"),
    "oncoming_clutch": ("oncoming_pressure_bar", "pressure"),
}


def _factor(kind: str, scales: Scales) -> float:
    """Multiply a physical channel by this to get the normalized signal."""
    if kind == "speed":
        return 1.0 / scales.speed_rpm
    if kind == "torque":
        return 1.0 / scales.torque_Nm
    return scales.clutch_gain_Nm_per_bar / scales.torque_Nm


@dataclass
class Experiment:
    """A gear shift: ``time`` [s] and ``channels`` (canonical name -> 1-D array).

    ``metadata`` holds anything JSON-serializable (source file, true plant parameters,
    shift command time, ...).  ``name`` identifies the shift in tables and reports.
    """

    time: np.ndarray
    channels: dict[str, np.ndarray]
    metadata: dict = field(default_factory=dict)
    name: str = "shift"

    def __post_init__(self):
        self.time = np.asarray(self.time, dtype=float)
        if self.time.ndim != 1 or self.time.size < 2:
            raise DataError(f"{self.name}: `time_s` must be a 1-D array of at least 2 samples")
        if not np.all(np.isfinite(self.time)):
            row = int(np.argmax(~np.isfinite(self.time)))
            raise DataError(f"{self.name}: `time_s` is not finite at row {row}; remove or fix it")
        d = np.diff(self.time)
        if np.any(d <= 0):
            row = int(np.argmax(d <= 0)) + 1
            raise DataError(
                f"{self.name}: `time_s` must be strictly increasing; row {row} "
                f"({self.time[row]:.6g} s) does not follow {self.time[row - 1]:.6g} s"
            )
        chans = {}
        for k, v in self.channels.items():
            a = np.asarray(v, dtype=float)
            if a.shape != self.time.shape:
                raise DataError(
                    f"{self.name}: channel `{k}` has {a.size} samples but `time_s` has "
                    f"{self.time.size}"
                )
            chans[k] = a
        self.channels = chans

    # --- access -------------------------------------------------------------------
    def __getitem__(self, channel: str) -> np.ndarray:
        if channel == "time_s":
            return self.time
        try:
            return self.channels[channel]
        except KeyError:
            raise DataError(
                f"{self.name}: no channel `{channel}`{suggest(channel, self.channels)}; "
                f"available: {', '.join(self.channels)}"
            ) from None

    def __contains__(self, channel: str) -> bool:
        return channel == "time_s" or channel in self.channels

    @property
    def units(self) -> dict[str, str]:
        return {k: CANONICAL_COLUMNS.get(k, "") for k in ["time_s", *self.channels]}

    @property
    def command_time(self) -> float:
        """The shift command's time [s] on ``time``'s axis: metadata ``command_time_s``
        (``shiftlab import``'s segments keep their log's time) or
        ``shift_command_time_s`` (the plant's), else 0."""
        for key in ("command_time_s", "shift_command_time_s"):
            if key in self.metadata:
                v = self.metadata[key]
                try:
                    tc = float(v) if not isinstance(v, bool) else np.nan
                except (TypeError, ValueError):
                    tc = np.nan
                if not np.isfinite(tc):
                    raise DataError(f"{self.name}: metadata `{key}` must be a finite time in "
                                    f"seconds, got {v!r}; fix or remove it in the sidecar")
                return tc
        return 0.0

    @property
    def time_from_command(self) -> np.ndarray:
        """Time since the shift command [s]: ``time - command_time`` (negative before)."""
        return self.time - self.command_time

    @property
    def dt(self) -> float:
        """Median sample interval [s]."""
        return float(np.median(np.diff(self.time)))

    def is_uniform(self, rtol: float = 1e-6) -> bool:
        d = np.diff(self.time)
        return bool(np.all(np.abs(d - d[0]) <= rtol * d[0] + 1e-12))

    # --- normalized model signals -------------------------------------------------
    def signal(self, name: str, scales: Scales) -> np.ndarray:
        """One normalized model signal (e.g. ``engine_speed``) as a float64 array."""
        if name not in SIGNAL_SOURCES:
            raise DataError(
                f"unknown model signal `{name}`{suggest(name, SIGNAL_SOURCES)}; "
                f"known: {', '.join(SIGNAL_SOURCES)}"
            )
        col, kind = SIGNAL_SOURCES[name]
        return self[col] * _factor(kind, scales)

    def signals(self, names, scales: Scales) -> np.ndarray:
        """Stack normalized signals into an array of shape (len(time), len(names))."""
        return np.stack([self.signal(n, scales) for n in names], axis=-1)

    @staticmethod
    def denormalize(name: str, values, scales: Scales) -> np.ndarray:
        """Inverse of :meth:`signal`: normalized model signal -> physical channel units."""
        col, kind = SIGNAL_SOURCES[name]
        return np.asarray(values) / _factor(kind, scales)

    # --- tables -------------------------------------------------------------------
    def to_frame(self):
        import pandas as pd

        return pd.DataFrame({"time_s": self.time, **self.channels})

    @classmethod
    def from_frame(cls, df, metadata: dict | None = None, name: str = "shift") -> Experiment:
        if "time_s" not in df.columns:
            raise DataError(
                f"{name}: no `time_s` column{suggest('time_s', df.columns)}; "
                "the time axis must be a column named `time_s` in seconds"
            )
        chans = {c: df[c].to_numpy(dtype=float) for c in df.columns if c != "time_s"}
        return cls(df["time_s"].to_numpy(dtype=float), chans, dict(metadata or {}), name)

    def missing(self, required=tuple(REQUIRED_COLUMNS)) -> list[str]:
        return [c for c in required if c not in self]

    def require(self, columns=tuple(REQUIRED_COLUMNS)) -> None:
        """Raise a DataError naming the first missing channel and the closest present one."""
        for c in columns:
            if c not in self:
                raise DataError(
                    f"{self.name}: missing required channel `{c}`"
                    f"{suggest(c, self.channels)}; add it or map your channel to it"
                )

    def digest(self) -> str:
        """SHA-256 (hex, 16 characters) of the samples: time and every channel (sorted by
        name, float64).  Two shifts of one name with other data get other digests."""
        import hashlib

        h = hashlib.sha256(np.ascontiguousarray(self.time, np.float64).tobytes())
        for k in sorted(self.channels):
            h.update(k.encode())
            h.update(np.ascontiguousarray(self.channels[k], np.float64).tobytes())
        return h.hexdigest()[:16]

    def slice(self, t0: float, t1: float) -> Experiment:
        """The samples with t0 <= time <= t1, time kept absolute."""
        m = (self.time >= t0) & (self.time <= t1)
        return Experiment(
            self.time[m], {k: v[m] for k, v in self.channels.items()},
            dict(self.metadata), self.name,
        )


def common_start(names, starts, dt: float) -> list[int]:
    """Per shift the leading samples it drops to reach the shifts' shared start on the
    time-since-command axis.

    names, starts [s]: each shift's name and first time since its command; dt [s]: the
    common sample interval.  The latest start is the shared one; a shift that starts more
    than half a sample earlier drops that one leading sample (a command between samples
    puts segments of one log up to a sample apart).  More than one sample earlier: a
    DataError naming both shifts and the fix.
    """
    starts = [float(s) for s in starts]
    start = max(starts)
    first = [max(int(np.ceil((start - s) / dt - 0.5 - 1e-9)), 0) for s in starts]
    for name, s, n in zip(names, starts, first, strict=True):
        if n > 1:
            latest = list(names)[starts.index(start)]
            raise DataError(
                f"{name}: starts {s:.4g} s from its shift command, {latest} {start:.4g} s; "
                "the shifts are fitted on one time axis (time since the command: `time_s` "
                "minus the sidecar's command_time_s, else `time_s`), so give them the same "
                "window around their command (`shiftlab import --before`), or trim the files")
    return first
