"""Data model and file formats: Experiment, canonical channels, loaders, resampling."""

from shiftlab.data.channel_map import ALIASES, ChannelMap
from shiftlab.data.experiment import (
    CANONICAL_COLUMNS,
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    SIGNAL_SOURCES,
    Experiment,
    Scales,
)
from shiftlab.data.io import (
    read_experiment,
    read_experiments,
    sidecar_path,
    write_ensemble,
    write_experiment,
)
from shiftlab.data.load import load_shift_file, load_shift_files
from shiftlab.data.mdf import read_mdf, write_mdf
from shiftlab.data.resample import resample
from shiftlab.data.segment import detect_upshifts, segment_upshifts
from shiftlab.data.units import convert
from shiftlab.data.validate import plausibility

__all__ = [
    "ALIASES",
    "CANONICAL_COLUMNS",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "SIGNAL_SOURCES",
    "ChannelMap",
    "Experiment",
    "Scales",
    "convert",
    "detect_upshifts",
    "load_shift_file",
    "load_shift_files",
    "plausibility",
    "read_experiment",
    "read_experiments",
    "read_mdf",
    "resample",
    "segment_upshifts",
    "sidecar_path",
    "write_ensemble",
    "write_experiment",
    "write_mdf",
]
