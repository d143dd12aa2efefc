"""Output: the variable registry, CF-annotated Datasets and netCDF files, and the snapshot sinks of a run.

The only part of heapflow that imports netCDF4.
"""

from .netcdf import (
    CONVENTIONS,
    OutputFileError,
    __version__,
    annotate,
    complete_records,
    declared_attributes,
    global_attributes,
    history_line,
    open_output,
    output_folder,
    partial_path,
    scene_of,
    write_atomically,
    write_netcdf,
)
from .sink import TIME_SERIES, SnapshotFile, SnapshotMemory, finish_run
from .variables import VARIABLES, Variable

__all__ = [
    "CONVENTIONS",
    "TIME_SERIES",
    "VARIABLES",
    "OutputFileError",
    "SnapshotFile",
    "SnapshotMemory",
    "Variable",
    "__version__",
    "annotate",
    "complete_records",
    "declared_attributes",
    "finish_run",
    "global_attributes",
    "history_line",
    "open_output",
    "output_folder",
    "partial_path",
    "scene_of",
    "write_atomically",
    "write_netcdf",
]
