"""Results on disk: streamed while simulating, memory-mapped when read.

A result directory holds
    result.json     header: format, version, status, particle and frame counts, fps, dtype,
                    the resolved scene
    faces.npy       triangles, (T, 3) int32
    positions.bin   raw little-endian positions, frame after frame: (frames, V, 3), dtype from
                    the header
    times.bin       raw little-endian float64 times [s], one per frame
    final.obj       the last finished frame as a mesh

Each frame is appended and flushed as soon as it is finished, so memory stays flat however long
the run and an interrupted run leaves every finished frame readable: the reader counts the frames
that are complete in both files and ignores a partly written last one.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Result",
    "ResultWriter",
    "load_result",
    "ResultError",
    "RESULT_FORMAT",
    "RESULT_VERSION",
]

RESULT_FORMAT = "clothsim-result"
RESULT_VERSION = 1
_HEADER = "result.json"
_FILES = (_HEADER, "faces.npy", "positions.bin", "times.bin", "final.obj")


class ResultError(ValueError):
    """A directory is not a readable clothsim result; the message names it and says why."""


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    os.replace(tmp, path)


def prepare_output_directory(directory: str | Path) -> Path:
    """Create `directory`, or check that an existing one may be overwritten.

    An existing directory may hold an earlier clothsim result (its files are replaced) or other
    files of the result's own (a video, exports); a non-empty directory that is not a result is
    refused, so that nothing of the user's is lost.
    """
    directory = Path(directory)
    if directory.exists():
        if not directory.is_dir():
            raise ResultError(f"{directory}: output path exists and is not a directory")
        if any(directory.iterdir()) and not (directory / _HEADER).exists():
            raise ResultError(
                f"{directory}: output directory is not empty and holds no clothsim result; "
                "choose another directory (--out) or empty it"
            )
    return directory


class ResultWriter:
    """Streams frames of one run into a result directory."""

    def __init__(
        self,
        directory: str | Path,
        *,
        scene: dict[str, Any],
        faces: np.ndarray,
        particle_count: int,
        fps: float,
        dtype: np.dtype | type = np.float32,
        extra=None,
    ):
        self.directory = prepare_output_directory(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        for name in _FILES:
            (self.directory / name).unlink(missing_ok=True)
        self.dtype = np.dtype(dtype).newbyteorder("<")
        self.faces = np.ascontiguousarray(faces, np.int32)
        np.save(self.directory / "faces.npy", self.faces)
        self.header: dict[str, Any] = {
            "format": RESULT_FORMAT,
            "version": RESULT_VERSION,
            "status": "running",
            "particle_count": int(particle_count),
            "frame_count": 0,
            "fps": float(fps),
            "dtype": self.dtype.str,
            "scene": scene,
            **(extra or {}),
        }
        _write_json_atomic(self.directory / _HEADER, self.header)
        self._positions = open(self.directory / "positions.bin", "wb")
        self._times = open(self.directory / "times.bin", "wb")
        self._last: np.ndarray | None = None
        self.frame_count = 0

    def write_frame(self, time: float, positions: np.ndarray) -> None:
        """Append one frame (positions (V, 3) [m] at `time` [s]) and flush it to the OS."""
        q = np.ascontiguousarray(positions, dtype=self.dtype)
        self._positions.write(q.tobytes())
        self._positions.flush()
        self._times.write(np.float64(time).astype("<f8").tobytes())
        self._times.flush()
        self._last = q
        self.frame_count += 1

    def close(self, status: str = "complete", **info: Any) -> None:
        """Finish the result: status is "complete", "interrupted" or "failed"."""
        self._positions.close()
        self._times.close()
        if self._last is not None:
            write_obj(self.directory / "final.obj", self._last, self.faces)
        self.header.update(status=status, frame_count=self.frame_count, **info)
        _write_json_atomic(self.directory / _HEADER, self.header)

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._positions.closed:
            status = "interrupted" if exc_type is KeyboardInterrupt else "failed"
            self.close(status if exc_type else "complete")


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh as OBJ with trimesh (vertex order kept)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, np.float64), faces=faces, process=False)
    Path(path).write_text(trimesh.exchange.obj.export_obj(mesh, include_normals=False), encoding="utf-8")


@dataclass
class Result:
    """A result read from disk.

    Attributes:
        directory: where it lives.
        positions: positions [m], shape (frames, V, 3), memory-mapped, dtype as written.
        faces: triangles, shape (T, 3), int32.
        times: frame times [s], shape (frames,), float64.
        header: the parsed result.json.
    """

    directory: Path
    positions: np.ndarray
    faces: np.ndarray
    times: np.ndarray
    header: dict[str, Any]

    @property
    def frame_count(self) -> int:
        return len(self.times)

    @property
    def fps(self) -> float:
        return self.header["fps"]

    @property
    def status(self) -> str:
        return self.header["status"]

    @property
    def scene(self):
        """The resolved scene the result was made from, as a `clothsim.Scene`."""
        from clothsim.scene import Scene

        return Scene.from_dict(self.header["scene"], source=str(self.directory / _HEADER))


def load_result(directory: str | Path) -> Result:
    """Open a result directory written by `Simulation.run` (complete or interrupted).

    Raises:
        ResultError: the directory or its header is missing or not a clothsim result.
    """
    directory = Path(directory)
    header_path = directory / _HEADER
    try:
        header = json.loads(header_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResultError(f"{directory}: not a clothsim result (no {_HEADER})") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ResultError(f"{header_path}: unreadable result header ({exc})") from None
    if header.get("format") != RESULT_FORMAT or header.get("version") != RESULT_VERSION:
        raise ResultError(f"{header_path}: not a clothsim result of version {RESULT_VERSION}")
    dtype = np.dtype(header["dtype"])
    v = int(header["particle_count"])
    frame_bytes = v * 3 * dtype.itemsize
    pos_path, times_path = directory / "positions.bin", directory / "times.bin"
    try:
        frames = min(pos_path.stat().st_size // frame_bytes, times_path.stat().st_size // 8)
        faces = np.load(directory / "faces.npy")
    except OSError as exc:
        raise ResultError(f"{directory}: incomplete result ({exc})") from None
    if frames == 0:
        positions = np.zeros((0, v, 3), dtype)
        times = np.zeros(0)
    else:
        positions = np.memmap(pos_path, dtype=dtype, mode="r", shape=(frames, v, 3))
        times = np.memmap(times_path, dtype="<f8", mode="r", shape=(frames,))
    return Result(directory, positions, faces, times, header)
