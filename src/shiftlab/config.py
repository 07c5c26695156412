"""One TOML file for every run option, validated against the options dataclasses.

Each section maps onto one options dataclass (``[identify]`` -> ``IdentifyOptions``, ...).
An unknown or misspelled key is an error that names the file, section and key and
suggests the right one; a wrong type or an out-of-range value names the expected one.
Config files are data only: nothing in them is ever executed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path

from shiftlab.errors import ConfigError, suggest


def read_toml(path) -> dict:
    """Parse a TOML file; syntax errors name the file and line."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found; check the path") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e}); fix the syntax there") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}); save it as UTF-8") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder; pass a TOML file") from None


def _type_ok(value, tp) -> bool:
    origin = typing.get_origin(tp)
    if tp is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in (list, tuple):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            return False
        inner = args[0] if args else typing.Any
        return all(_type_ok(v, inner) for v in value)
    if origin is dict or tp is dict:
        return isinstance(value, dict)
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _describe(tp) -> str:
    if typing.get_origin(tp) is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def build_options(cls, values: dict, where: str):
    """Instantiate dataclass ``cls`` from ``values``, validating keys and types.

    ``where`` names the source for messages, e.g. ``"run.toml [identify]"``.
    Range checks live in the dataclass's ``__post_init__`` (raise ConfigError there).
    """
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: must be a table of options, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    for k, v in values.items():
        if k not in fields:
            raise ConfigError(f"{where}: unknown key `{k}`{suggest(k, fields)}; "
                              f"valid keys: {', '.join(fields)}")
        if not _type_ok(v, hints[k]):
            raise ConfigError(f"{where}: `{k}` must be {_describe(hints[k])}, got {v!r}")
    try:
        return cls(**values)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def load_section(path, section: str, cls, sections: dict | None = None,
                 overrides: dict | None = None):
    """Options of one section of config file ``path`` (defaults when absent or no file);
    ``overrides`` (e.g. command-line flags) replace the file's values before the options
    are checked, so a check across keys sees what the run will use."""
    if path is None:
        return build_options(cls, dict(overrides or {}), "the command-line options") \
            if overrides else cls()
    data = read_toml(path)
    # every command reads one file: a misspelled section is an error everywhere, not only
    # in `config --check` (identify and optimize ran on the defaults instead)
    sections = _section_classes() if sections is None else sections
    unknown = set(data) - set(sections)
    if unknown:
        k = sorted(unknown)[0]
        raise ConfigError(f"{path}: unknown section `[{k}]`{suggest(k, sections)}; "
                          f"valid sections: {', '.join(sections)}")
    values = data.get(section, {})
    if overrides:
        if not isinstance(values, dict):
            raise ConfigError(f"{path} [{section}]: must be a table of options, got "
                              f"{type(values).__name__}")
        values = {**values, **overrides}
    return build_options(cls, values, f"{path} [{section}]")


# --- the run configuration: one section per options dataclass ---------------------------


#: the lowest sample rate a shift is resampled or simulated at [Hz]
MIN_RATE_HZ = 20.0
#: the highest (the plant's research acquisition is 1 kHz; to_experiment takes 10 kHz)
MAX_RATE_HZ = 10000.0


@dataclasses.dataclass
class DataOptions:
    """How logs are read.  channel_map: your channel name -> canonical column (e.g.
    EngSpeed = "engine_speed_rpm", or with its unit ["engine_speed_rpm", "1/min"] or
    { channel = "engine_speed_rpm", unit = "1/min" }); units: your channel name -> unit
    (rpm, rad/s, 1/min, N*m, %, bar, kPa, ...); reference_torque_Nm: for torques logged
    in % of a reference; rate_hz: resampling rate [Hz] (unset: import resamples to 100
    Hz, identify and optimize keep a table's own rate and read MDF logs at 100 Hz);
    check_plausibility: false reads files whose values look implausible (wrong units, a
    logging glitch, a gap in a table's time axis, which a table at its own rate keeps as
    one long step) instead of refusing them (a gap is refused either way where the file
    is resampled - rate_hz, import, MDF4 logs - since resampling would invent its
    samples).  These keys reach
    every command that reads shift files; segment (cut 1-2 upshifts out of long logs,
    each stretch between logging gaps on its own) and before_s / after_s (the window
    around each shift command [s]) are import's, since identify and optimize take one
    shift per file."""

    channel_map: dict = dataclasses.field(default_factory=dict)
    units: dict = dataclasses.field(default_factory=dict)
    reference_torque_Nm: float | None = None
    rate_hz: float | None = None
    segment: bool = False
    before_s: float = 0.3
    after_s: float = 0.9
    check_plausibility: bool = True

    def __post_init__(self):
        if self.rate_hz is not None and not MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ:
            raise ConfigError(f"`rate_hz` must lie in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, "
                              f"got {self.rate_hz}: a shift's ~0.3 s torque and inertia "
                              "phases need several samples each (100 Hz is the usual CAN "
                              "rate)")
        if not (math.isfinite(self.before_s) and math.isfinite(self.after_s)
                and self.before_s >= 0 and self.after_s > 0):
            raise ConfigError("`before_s` must be >= 0 and `after_s` > 0 [s], both finite, "
                              f"got {self.before_s} and {self.after_s}")
        r = self.reference_torque_Nm
        if r is not None and (isinstance(r, bool) or not math.isfinite(r) or r <= 0):
            raise ConfigError(f"`reference_torque_Nm` must be a positive torque [N*m], got {r}")
        from shiftlab.data import units as _units
        from shiftlab.errors import DataError

        for k, u in self.units.items():  # named as the `units` entry it is
            if not isinstance(u, str) or not _units.is_known(u):
                raise ConfigError(
                    f"`units`: `{k} = \"{u}\"` is not a unit shiftlab knows"
                    f"{_units.suggest_unit(str(u))}; known: "
                    + ", ".join(_units.SPELLED_UNITS))
        try:  # `config --check` must catch a misspelled target channel or unit too
            self.channel_map_object()
        except DataError as e:
            raise ConfigError(str(e).replace("channel map: ", "`channel_map`: ", 1)) from None

    def channel_map_object(self):
        """The ChannelMap of ``channel_map``, ``units`` and ``reference_torque_Nm`` (None
        when none is given): a ``channel_map`` entry is a canonical channel,
        ``[canonical, unit]`` or ``{ channel = ..., unit = ... }``; a unit in ``units``
        completes it.  A unit given for a channel shiftlab recognizes by name (not in
        channel_map) maps that channel explicitly, so the unit is applied, never dropped."""
        from shiftlab.data import ChannelMap
        from shiftlab.data.channel_map import parse_entry
        from shiftlab.errors import DataError

        if not self.channel_map and not self.units and self.reference_torque_Nm is None:
            return None
        mapping = {}
        for k, v in self.channel_map.items():
            canon, unit = parse_entry(k, v)
            also = self.units.get(k)
            if unit is not None and also is not None and unit != also:
                raise DataError(f"channel map: `{k}` has unit `{unit}` there and `{also}` "
                                "in `units`; give its unit in one place")
            mapping[k] = (canon, unit if unit is not None else also)
        names = ChannelMap({})
        for k, unit in self.units.items():
            if k in mapping:
                continue
            hit = names.resolve(k)
            if hit is None:
                raise DataError(f"`units` names `{k}`, which is neither in `channel_map` nor "
                                "a channel name shiftlab recognizes; map it: "
                                f"channel_map = {{ {k} = \"<canonical channel>\" }}")
            mapping[k] = (hit[0], unit)
        return ChannelMap(mapping, reference_torque_Nm=self.reference_torque_Nm)

    def loader_args(self) -> dict:
        """The keyword arguments of :func:`shiftlab.data.load_shift_file` (and of
        ``load_shift_files``, ``identify_files``) for these options: the one place the
        [data] keys reach the loader, so every command reads shift files alike."""
        return {"channel_map": self.channel_map_object(), "rate": self.rate_hz,
                "check_plausibility": self.check_plausibility}


@dataclasses.dataclass
class EvaluateOptions:
    """Plant evaluation of an optimized profile: shifts = number of plant variations,
    seed = their random seed."""

    shifts: int = 20
    seed: int = 1

    def __post_init__(self):
        if self.shifts < 1:
            raise ConfigError(f"`shifts` must be >= 1, got {self.shifts}")
        if self.seed < 0:
            raise ConfigError(f"`seed` must be >= 0 (a random seed), got {self.seed}")


@dataclasses.dataclass
class DemoOptions:
    """`shiftlab demo`: train = shifts used for training, validate = held-out shifts,
    seed = plant ensemble seed; plant_robust = also tune the feedforward over truth-plant
    variations (the demo's data come from that plant, so it stands for the vehicle)."""

    train: int = 10
    validate: int = 1
    seed: int = 0
    plant_robust: bool = True

    def __post_init__(self):
        if self.train < 1 or self.validate < 1:
            raise ConfigError("`train` and `validate` must be >= 1")
        if self.seed < 0:
            raise ConfigError(f"`seed` must be >= 0 (a random seed), got {self.seed}")


def _section_classes() -> dict:
    from shiftlab.identify.options import IdentifyOptions

    classes = {"data": DataOptions, "identify": IdentifyOptions}
    from shiftlab.control import ControlOptions

    classes["control"] = ControlOptions
    classes["evaluate"] = EvaluateOptions
    classes["demo"] = DemoOptions
    return classes


@dataclasses.dataclass
class RunConfig:
    """Every section of a config file as its options object."""

    sections: dict
    path: Path | None = None

    def __getattr__(self, name):
        try:
            return self.__dict__["sections"][name]
        except KeyError:
            raise AttributeError(name) from None


def load_config(path=None) -> RunConfig:
    """Read and validate a whole config file (defaults for every absent section)."""
    classes = _section_classes()
    data = read_toml(path) if path is not None else {}
    unknown = set(data) - set(classes)
    if unknown:
        k = sorted(unknown)[0]
        raise ConfigError(f"{path}: unknown section `[{k}]`{suggest(k, classes)}; "
                          f"valid sections: {', '.join(classes)}")
    return RunConfig({name: build_options(cls, data.get(name, {}), f"{path} [{name}]")
                      for name, cls in classes.items()}, Path(path) if path else None)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


EXAMPLE_VALUES = {
    "data": {"channel_map": {"EngSpeed": "engine_speed_rpm",
                             "TransInputShaftSpeed": "turbine_speed_rpm"},
             "units": {"TransInputShaftSpeed": "rad/s"}},
}


def example_config() -> str:
    """A commented TOML file with every section and key at its default value (the
    channel map and units are examples, commented out)."""
    import textwrap

    lines = ["# shiftlab run configuration (every key shown at its default; the [data]",
             "# channel_map and units lines are commented-out examples for your names).",
             "# Use with: shiftlab import/identify/optimize/evaluate/demo ... --config "
             "this.toml", ""]
    for name, cls in _section_classes().items():
        doc = " ".join((cls.__doc__ or "").split())
        lines += ["# " + ln for ln in textwrap.wrap(doc, 88)]
        lines.append(f"[{name}]")
        default = cls()
        for f in dataclasses.fields(cls):
            v = getattr(default, f.name)
            example = EXAMPLE_VALUES.get(name, {}).get(f.name)
            if example is not None:  # an example, not a default: a user's file must
                # not read TransInputShaftSpeed as rad/s because the demo wrote it
                lines.append(f"# {f.name} = {_toml_value(example)}")
            elif v is None:
                lines.append(f"# {f.name} = ...")
            else:
                lines.append(f"{f.name} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)
