"""The receiver's per-frame files (``--save`` in ``--out``, the last ``--keep-last``
of each sensor kept), and the check of its output settings."""

from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Mapping
from os import PathLike
from pathlib import Path
from typing import Any

from surfpatch.codec import Grid, SurfpatchError, save_grid

from .wire import Message

__all__ = ["SAVE_FORMATS", "SAVE_MAX_SAMPLES", "SavedFiles", "LastGrids", "check_outputs"]

#: --save types: a file suffix, or ``points`` (a .ply point cloud in metres).
SAVE_FORMATS = ("npy", "png", "ply", "obj", "pcd", "points")
#: The largest grid (samples) a --save type is written for.  A mesh peaks at about 80
#: bytes a sample, and OBJ's text takes 9 us a sample (results/reliability.md, "Sink
#: cost"): these keep one file within about 630 MB and 10 s (the receiver's loop, which
#: writes them, ticks the watchdog meanwhile).  A larger grid fails that type
#: (``save_failed``, the record quarantined) and the others are written.  The other
#: types take anything --max-samples lets through (16.8 M samples: at most 1.8 s and
#: 1 GB, and 4.1 s more for a distorted camera's first rays).
SAVE_MAX_SAMPLES = {"obj": 1 << 20, "ply": 1 << 23}


def check_outputs(s: "Mapping[str, Any]") -> None:
    """SurfpatchError (one line) for output settings a receiver cannot start with."""
    for ext in s["save"]:
        if ext not in SAVE_FORMATS:
            raise SurfpatchError(f"receiver: --save {ext}: choose {', '.join(SAVE_FORMATS)}")
    if (s["save"] or s["save-last"]) and not s["out"]:
        raise SurfpatchError("receiver: --save and --save-last need --out DIR")
    if s["record"] and not Path(s["record"]).resolve().parent.is_dir():
        raise SurfpatchError(f"receiver: --record {s['record']}: its folder does not exist")
    if s.get("fuse"):
        _check_fusion(s)


def _check_fusion(s: "Mapping[str, Any]") -> None:
    import importlib.util
    if not (s["fuse-out"] or s["out"]):
        raise SurfpatchError("receiver: --fuse needs --fuse-out FILE or --out DIR (for DIR/scene.ply)")
    if s["fuse-out"] and not Path(s["fuse-out"]).resolve().parent.is_dir():
        raise SurfpatchError(f"receiver: --fuse-out {s['fuse-out']}: its folder does not exist")
    if s["fuse-poses"] != "record" and not Path(s["fuse-poses"]).is_file():
        raise SurfpatchError(f"receiver: --fuse-poses {s['fuse-poses']}: no such trajectory file (or give record)")
    if importlib.util.find_spec("open3d") is None:
        raise SurfpatchError("receiver: --fuse needs open3d, which is not installed here: pip install "
                             "'surfpatch[mesh]'")


class SavedFiles:
    """Writes each frame's --save files as ``<sensor>_<seq>.<ext>``; ``keep`` > 0 keeps
    only the files of a sensor's last ``keep`` frames.  A file is never written over:
    when the name is taken (a second replay's seqs start at 0 again) the frame is
    ``<sensor>_<seq>.1.<ext>``, ``.2``, and so on."""

    def __init__(self, out: "str | PathLike[str]", keep: int = 0,
                 progress: "Callable[[], object] | None" = None) -> None:
        self.out, self.keep, self.progress = Path(out), keep, progress
        self.history: "dict[str, deque[list[Path]]]" = {}      # sensor -> deque of each frame's paths

    def write(self, message: Message, grid: Grid, types: "Iterable[str]") -> "list[tuple[str, Exception]]":
        """Write the files; return the failures as (type, exception) pairs.  A frame a
        type cannot hold (a PNG of negative depths) or a full disk fails that type
        only: the others and the stream go on (exiting would crash-loop a reliable
        receiver on the same record for ever)."""
        paths: "list[Path]" = []
        failed: "list[tuple[str, Exception]]" = []
        for ext in types:
            suffix = "_points.ply" if ext == "points" else f".{ext}"
            path = _free(self.out, f"{message.sensor}_{message.seq:08d}", suffix)
            limit = SAVE_MAX_SAMPLES.get(ext)
            if limit is not None and grid.z_mm.size > limit:
                failed.append((ext, SurfpatchError(f"a grid of {grid.z_mm.size} samples is over the {limit} "
                                                   f"this type is written for (--save pcd or points take any size)")))
                continue
            try:
                save_grid(grid, path, points=ext == "points", progress=self.progress)
            except (SurfpatchError, OSError) as exc:
                failed.append((ext, exc))
                continue
            paths.append(path)
        if self.keep:
            history = self.history.setdefault(message.sensor, deque())
            history.append(paths)
            while len(history) > self.keep:
                for old in history.popleft():
                    old.unlink(missing_ok=True)
        return failed


def _free(folder: Path, stem: str, suffix: str) -> Path:
    path, number = folder / f"{stem}{suffix}", 0
    while path.exists():
        number += 1
        path = folder / f"{stem}.{number}{suffix}"
    return path


class LastGrids:
    """--save-last: each sensor's last (message, grid), for the last ``limit`` sensors
    seen (a flood of sensor names must not keep a grid each)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._last: "OrderedDict[str, tuple[Message, Grid]]" = OrderedDict()

    def keep(self, message: Message, grid: Grid) -> None:
        self._last[message.sensor] = (message, grid)
        self._last.move_to_end(message.sensor)
        while len(self._last) > self.limit:
            self._last.popitem(last=False)

    def values(self) -> "list[tuple[Message, Grid]]":
        return list(self._last.values())
