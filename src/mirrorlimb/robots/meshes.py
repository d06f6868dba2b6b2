"""Mesh decimation with a per-user cache.

Robot meshes from example-robot-data are detailed (G1 + Dex3: ~629k faces); MuJoCo spends most of
its compile time on them (convex hulls for collision). :class:`MeshCache` simplifies each STL
file once to a target face count with fast-simplification and keeps the result under a cache
directory, keyed by the SHA-256 of the source file's bytes and the target face count, so an
edited source or a different target never reuses a stale file.
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mirrorlimb.errors import RobotError

_STL_HEADER_BYTES = 80
_STL_RECORD = np.dtype(
    [("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")],
)


def default_cache_dir() -> Path:
    """Per-user cache directory for decimated meshes."""
    import platformdirs

    return Path(platformdirs.user_cache_dir("mirrorlimb")) / "meshes"


def read_stl(path: Path) -> NDArray[np.float64]:
    """Triangles of an STL file (binary or ASCII), shape (n_faces, 3, 3), metres as stored."""
    data = path.read_bytes()
    if len(data) >= _STL_HEADER_BYTES + 4:
        (n,) = struct.unpack_from("<I", data, _STL_HEADER_BYTES)
        if len(data) == _STL_HEADER_BYTES + 4 + 50 * n:
            rec = np.frombuffer(data, dtype=_STL_RECORD, count=n, offset=_STL_HEADER_BYTES + 4)
            return rec["v"].astype(np.float64)
    text = data.decode("ascii", errors="replace")
    if not text.lstrip().startswith("solid"):
        raise RobotError(f"{path}: not an STL file (neither binary nor ASCII)")
    values = [
        [float(x) for x in line.split()[1:4]]
        for line in text.splitlines()
        if line.strip().startswith("vertex")
    ]
    if not values or len(values) % 3:
        raise RobotError(f"{path}: ASCII STL with {len(values)} vertices (need 3 per facet)")
    return np.asarray(values, dtype=np.float64).reshape(-1, 3, 3)


def write_stl(path: Path, points: NDArray[np.float64], faces: NDArray[np.int64]) -> None:
    """Write a binary STL with per-face normals. ``points`` (n, 3), ``faces`` (m, 3) indices."""
    tri = points[faces]  # (m, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, norm, out=np.zeros_like(normal), where=norm > 0)
    rec = np.zeros(len(faces), dtype=_STL_RECORD)
    rec["normal"] = normal
    rec["v"] = tri
    header = b"mirrorlimb decimated mesh".ljust(_STL_HEADER_BYTES, b" ")
    payload = header + struct.pack("<I", len(faces)) + rec.tobytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def simplify_triangles(
    tri: NDArray[np.float64], target_faces: int
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Weld vertices of ``tri`` (n, 3, 3) and simplify to about ``target_faces`` faces."""
    import fast_simplification

    points, inverse = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.int64)
    # Degenerate faces (two corners welded together) only confuse the simplifier.
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    faces = faces[keep]
    if len(faces) <= target_faces:
        return points, faces
    out_points, out_faces = fast_simplification.simplify(
        points, faces.astype(np.int32), target_count=target_faces
    )[:2]
    return np.asarray(out_points, dtype=np.float64), np.asarray(out_faces, dtype=np.int64)


class MeshCache:
    """Decimated copies of STL meshes under ``cache_dir``.

    ``hits`` / ``misses`` count distinct files looked up since construction (a miss runs the
    simplifier; a file referenced twice, e.g. as visual and collision mesh, counts once).
    """

    def __init__(self, cache_dir: Path | None = None) -> None:
        self.cache_dir = cache_dir if cache_dir is not None else default_cache_dir()
        self.hits = 0
        self.misses = 0
        self.passthrough = 0
        self._memo: dict[tuple[Path, int], Path] = {}

    def key(self, source: Path, target_faces: int) -> str:
        """Cache key: SHA-256 of the source bytes (first 24 hex) + target face count."""
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:24]
        return f"{digest}_f{target_faces}"

    def decimated(self, source: Path, target_faces: int) -> Path:
        """Path of a copy of ``source`` with at most about ``target_faces`` faces.

        Non-STL files, and STL files already at or under the target, are returned unchanged.
        """
        memo_key = (source, target_faces)
        found = self._memo.get(memo_key)
        if found is None:
            found = self._memo[memo_key] = self._lookup(source, target_faces)
        return found

    def _lookup(self, source: Path, target_faces: int) -> Path:
        if source.suffix.lower() != ".stl":
            self.passthrough += 1
            return source
        out = self.cache_dir / f"{source.stem}_{self.key(source, target_faces)}.stl"
        if out.exists():
            self.hits += 1
            return out
        tri = read_stl(source)
        if len(tri) <= target_faces:
            self.passthrough += 1
            return source
        self.misses += 1
        points, faces = simplify_triangles(tri, target_faces)
        write_stl(out, points, faces)
        return out
