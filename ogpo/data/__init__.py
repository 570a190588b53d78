"""Demonstration readers: one module per file format, each returning a `DemoSet`."""

from pathlib import Path

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet


def read_demos(path: Path | str) -> DemoSet:
    """Pick the reader from the file's format."""
    path = Path(path)
    if path.suffix == ".npz":
        from ogpo.data.ogbench_npz import read_ogbench_npz

        return read_ogbench_npz(path)
    raise OGPOError(f"{path}: unknown demonstration format {path.suffix!r}; supported: .npz (OGBench layout)")


__all__ = ["DemoSet", "read_demos"]
