"""Scene files: coloured point clouds as PLY (ASCII or binary) and NPZ.

PLY: a ``vertex`` element with float or double ``x, y, z`` and integer ``red, green, blue``
(``r, g, b`` and ``diffuse_red`` ... are accepted too); other vertex properties are skipped,
other elements (faces) ignored. Formats ``ascii``, ``binary_little_endian`` and
``binary_big_endian``. Colours stored as floats in [0, 1] are scaled to 0..255.

NPZ: arrays ``xyz`` (N, 3) float, ``rgb`` (N, 3) uint8, optionally ``actor_path_enu_m``
(K, 3) route waypoints, ``actor_speed_m_s`` (scalar, maximum walking speed),
``actor_xyz`` / ``actor_rgb`` (the actor's appearance cloud in its body frame),
``duration_s`` and ``seed``. Coordinates are ENU metres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ...planner.cloud import RgbCloud
from ...planner.errors import CloudError
from .scene import SceneError


class SceneFileError(SceneError):
    """A scene file cannot be read: missing, truncated or in an unsupported layout."""


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_COLOUR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)


def _parse_header(
    raw: bytes, path: Path
) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise SceneFileError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    nl = raw.find(b"\n", end)
    body_start = len(raw) if nl < 0 else nl + 1
    fmt = ""
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format":
            fmt = w[1] if len(w) > 1 else ""
        elif w[0] == "element" and len(w) == 3:
            try:
                count = int(w[2])
            except ValueError as exc:
                raise SceneFileError(f"{path}: bad element count in {line!r}") from exc
            elements.append((w[1], count, []))
        elif w[0] == "property" and elements:
            if w[1] == "list":
                elements[-1][2].append(("list", w[-1]))
            elif len(w) == 3 and w[1] in _PLY_TYPES:
                elements[-1][2].append((w[2], _PLY_TYPES[w[1]]))
            else:
                raise SceneFileError(f"{path}: unsupported PLY property {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SceneFileError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, body_start


def read_ply(path: str | Path) -> RgbCloud:
    """Read a coloured point cloud from a PLY file (see module docstring)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SceneFileError(f"{p}: cannot read: {exc}") from exc
    fmt, elements, start = _parse_header(raw, p)
    if not elements or elements[0][0] != "vertex":
        raise SceneFileError(f"{p}: the first PLY element must be 'vertex'")
    _, n, props = elements[0]
    if any(t == "list" for _, t in props):
        raise SceneFileError(f"{p}: list properties in the vertex element are not supported")
    names = [nm for nm, _ in props]
    for need in ("x", "y", "z"):
        if need not in names:
            raise SceneFileError(f"{p}: vertex element has no '{need}' property")
    cnames = next((c for c in _COLOUR_NAMES if all(x in names for x in c)), None)
    if fmt == "ascii":
        lines = raw[start:].decode("ascii", errors="replace").split("\n")
        rows = [ln for ln in lines if ln.strip()][:n]
        if len(rows) < n:
            raise SceneFileError(f"{p}: expected {n} vertices, found {len(rows)}")
        try:
            table = np.array([ln.split()[: len(props)] for ln in rows], dtype=np.float64)
        except ValueError as exc:
            raise SceneFileError(f"{p}: malformed ASCII vertex row: {exc}") from exc
        if table.shape != (n, len(props)):
            raise SceneFileError(f"{p}: vertex rows have fewer than {len(props)} values")
        cols = {nm: table[:, k] for k, nm in enumerate(names)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(nm, order + t) for nm, t in props])
        if len(raw) - start < n * dt.itemsize:
            raise SceneFileError(
                f"{p}: truncated: {n} vertices need {n * dt.itemsize} bytes, "
                f"file has {len(raw) - start}"
            )
        arr = np.frombuffer(raw, dtype=dt, count=n, offset=start)
        cols = {nm: arr[nm].astype(np.float64) for nm in names}
    xyz = np.column_stack([cols["x"], cols["y"], cols["z"]])
    if cnames is None:
        rgb = np.full((n, 3), 200, np.uint8)
    else:
        c = np.column_stack([cols[k] for k in cnames])
        float_colour = any(dict(props)[k].startswith("f") for k in cnames)
        if float_colour and c.size and c.max() <= 1.0:
            c = c * 255.0
        rgb = np.clip(np.rint(c), 0, 255).astype(np.uint8)
    try:
        return RgbCloud(xyz.astype(np.float32), rgb)
    except CloudError as exc:
        raise SceneFileError(f"{p}: {exc}") from exc


def write_ply(path: str | Path, cloud: RgbCloud, *, binary: bool = True) -> None:
    """Write ``cloud`` as PLY (binary_little_endian by default, or ascii)."""
    p = Path(path)
    n = len(cloud)
    fmt = "binary_little_endian" if binary else "ascii"
    header = (
        f"ply\nformat {fmt} 1.0\ncomment darhp sim scene (ENU metres)\nelement vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    if binary:
        dt = np.dtype(
            [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
        )
        arr = np.empty(n, dt)
        arr["x"], arr["y"], arr["z"] = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
        arr["r"], arr["g"], arr["b"] = cloud.rgb[:, 0], cloud.rgb[:, 1], cloud.rgb[:, 2]
        p.write_bytes(header.encode("ascii") + arr.tobytes())
    else:
        body = "\n".join(
            f"{x:.6g} {y:.6g} {z:.6g} {r} {g} {b}"
            for (x, y, z), (r, g, b) in zip(cloud.xyz.tolist(), cloud.rgb.tolist())
        )
        p.write_text(header + body + "\n", encoding="ascii")


def read_npz(path: str | Path) -> dict[str, Any]:
    """Read an NPZ scene: {'cloud': RgbCloud, 'actor_path_enu_m': (K, 3) | None,
    'actor_speed_m_s': float | None, 'actor_cloud': RgbCloud | None,
    'duration_s': float | None, 'seed': int | None}."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise SceneFileError(f"{p}: cannot read NPZ: {exc}") from exc
    for need in ("xyz", "rgb"):
        if need not in data:
            raise SceneFileError(f"{p}: NPZ has no '{need}' array (has {sorted(data)})")
    try:
        cloud = RgbCloud(np.asarray(data["xyz"], np.float32), data["rgb"])
        actor = None
        if "actor_xyz" in data and "actor_rgb" in data:
            actor = RgbCloud(np.asarray(data["actor_xyz"], np.float32), data["actor_rgb"])
    except CloudError as exc:
        raise SceneFileError(f"{p}: {exc}") from exc
    route = None
    if "actor_path_enu_m" in data:
        route = np.asarray(data["actor_path_enu_m"], np.float64)
        if route.ndim != 2 or route.shape[1] != 3 or route.shape[0] < 2:
            raise SceneFileError(
                f"{p}: actor_path_enu_m has shape {route.shape}; expected (K >= 2, 3)"
            )

    def scalar(key: str) -> float | None:
        if key not in data:
            return None
        v = np.asarray(data[key])
        if v.size != 1 or not np.isfinite(v.reshape(-1)[0]):
            raise SceneFileError(f"{p}: {key} must be one finite number, got shape {v.shape}")
        return float(v.reshape(-1)[0])

    speed = scalar("actor_speed_m_s")
    if speed is not None and not speed > 0:
        raise SceneFileError(f"{p}: actor_speed_m_s must be > 0, got {speed}")
    seed = scalar("seed")
    return {
        "cloud": cloud,
        "actor_path_enu_m": route,
        "actor_speed_m_s": speed,
        "actor_cloud": actor,
        "duration_s": scalar("duration_s"),
        "seed": None if seed is None else int(seed),
    }


def write_npz(
    path: str | Path,
    cloud: RgbCloud,
    *,
    actor_path_enu_m: np.ndarray | None = None,
    actor_speed_m_s: float | None = None,
    actor_cloud: RgbCloud | None = None,
    duration_s: float | None = None,
    seed: int | None = None,
) -> None:
    """Write an NPZ scene (compressed) with the keys of :func:`read_npz`."""
    arrays: dict[str, np.ndarray] = {"xyz": np.asarray(cloud.xyz), "rgb": np.asarray(cloud.rgb)}
    if actor_path_enu_m is not None:
        arrays["actor_path_enu_m"] = np.asarray(actor_path_enu_m, np.float64)
    if actor_speed_m_s is not None:
        arrays["actor_speed_m_s"] = np.array(float(actor_speed_m_s))
    if actor_cloud is not None:
        arrays["actor_xyz"] = np.asarray(actor_cloud.xyz)
        arrays["actor_rgb"] = np.asarray(actor_cloud.rgb)
    if duration_s is not None:
        arrays["duration_s"] = np.array(float(duration_s))
    if seed is not None:
        arrays["seed"] = np.array(int(seed))
    try:
        with open(Path(path), "wb") as f:  # a file object: numpy adds no ".npz" suffix
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
    except OSError as exc:
        raise SceneFileError(f"{path}: cannot write: {exc}") from exc
