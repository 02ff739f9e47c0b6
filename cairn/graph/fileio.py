"""Path-or-open-file arguments for the readers and writers of map products and exports."""
from __future__ import annotations

import contextlib
import io
import os
from typing import IO, Iterator

PathOrFile = str | os.PathLike | IO


@contextlib.contextmanager
def opened(file: PathOrFile, mode: str = "r") -> Iterator[IO]:
    """Yield an open file: ``file`` itself if it is one (left open), else the path opened in ``mode``."""
    if isinstance(file, (str, os.PathLike)):
        kwargs = {} if "b" in mode else {"encoding": "utf-8", "newline": None if "r" in mode else "\n"}
        with open(file, mode, **kwargs) as f:
            yield f
    elif isinstance(file, io.IOBase) or hasattr(file, "read") or hasattr(file, "write"):
        yield file
    else:
        raise TypeError(f"expected a path or an open file, got {type(file).__name__}")
