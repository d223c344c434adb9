"""Opening the HDF5 files every stage writes, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import h5py

from ..errors import DgclocError


def open_h5(path: Path, mode: str) -> h5py.File:
    try:
        return h5py.File(path, mode, libver="latest")
    except (OSError, ValueError) as err:
        if mode == "r" and not Path(path).exists():
            raise DgclocError("file not found", path) from None
        raise DgclocError(f"cannot open HDF5 file ({err})", path) from None
