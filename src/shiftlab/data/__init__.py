"""Data model and file formats: Experiment, canonical channels, loaders, resampling."""

from shiftlab.data.experiment import (
    CANONICAL_COLUMNS,
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    SIGNAL_SOURCES,
    Experiment,
    Scales,
)

__all__ = [
    "CANONICAL_COLUMNS",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "SIGNAL_SOURCES",
    "Experiment",
    "Scales",
]
