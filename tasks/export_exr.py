"""OpenEXR motion texture: world positions of joints and markers as a float32 image.

Layout
    One scanline image, ZIP compressed (lossless), channels ``R, G, B, A`` and
    ``origin``, all float32. Row ``i`` (from the top, increasing y) is frame ``i``; column ``k`` is point
    ``k``: the skeleton's joints in index order, then the markers. ``R, G, B`` are the
    point's ``x, y, z`` in metres in the frame the header states (by default +Y up,
    ``tasks.export_bvh.LAB_TO_Y_UP``: X = lab x, Y = lab z, Z = -lab y); ``A`` is 1
    everywhere, so image tools show every texel opaque; ``origin`` is the sample's
    origin code (0 measured, 1-6 filled by a method, 254 flagged invalid by the
    recorder, 255 missing, as in ``schemas.conventions``), so no texel passes a fill, a
    flagged sample or a gap off as a measurement.
    A missing sample is NaN in ``R, G, B``.
Header attributes (``mocap/`` prefix)
    ``rate`` (Hz) and ``frames``, ``points`` and ``point_kinds`` (string vectors),
    ``length_unit``, ``axes``, ``lab_to_export`` (row-major, as text), ``origin_codes``,
    ``first_frame``; ``metadata`` a JSON string with every one of those numbers exact
    (EXR numeric attributes are 32-bit) and ``provenance`` the provenance JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import OpenEXR

from schemas.conventions import ORIGIN_FLAGGED, documented_origin_names
from schemas.motion import MotionResult
from schemas.tables import MarkerSamples
from tasks.export_bvh import LAB_TO_Y_UP

# 1.1.0: the origin code moved from A into a channel of its own; A is 1.
ALGORITHM_VERSION: Final = "1.1.0"
PREFIX: Final = "mocap/"
KIND_JOINT: Final = "joint"
KIND_MARKER: Final = "marker"
ORIGIN_CHANNEL: Final = "origin"


@dataclass(frozen=True)
class MotionTexture:
    """The image and header of a motion texture.

    xyz float32 ``(F, N, 3)`` metres in the export frame (NaN where missing); origin
    float32 ``(F, N)`` origin codes; names and kinds ``(N,)``; attributes the header
    attributes without the ``mocap/`` prefix.
    """

    xyz: np.ndarray
    origin: np.ndarray
    names: tuple[str, ...]
    kinds: tuple[str, ...]
    attributes: dict[str, Any]


def motion_texture(
    motion: MotionResult | None = None,
    markers: MarkerSamples | None = None,
    *,
    provenance: dict[str, Any] | None = None,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
) -> MotionTexture:
    """Build the texture of joints (``motion``) and/or ``markers`` (same frames)."""
    sources = [s for s in (motion, markers) if s is not None]
    if not sources:
        raise ValueError("a motion texture needs joints, markers or both")
    n_frames = sources[0].n_frames
    if any(s.n_frames != n_frames for s in sources) or n_frames < 1:
        raise ValueError("joints and markers must share the same, non-zero, number of frames")
    if motion is not None and markers is not None and motion.rate != markers.rate:
        raise ValueError("joints and markers must share one rate")
    c = np.asarray(lab_to_export, dtype=np.float64)
    blocks, origins, names, kinds = [], [], [], []
    if motion is not None:
        blocks.append(motion.world_positions)
        origins.append(motion.joint_origin)
        names += motion.skeleton.joint_names
        kinds += [KIND_JOINT] * motion.skeleton.n_joints
    if markers is not None:
        blocks.append(markers.positions)
        origins.append(markers.origin)
        names += markers.labels
        kinds += [KIND_MARKER] * markers.n_points
    xyz = (np.concatenate(blocks, axis=1) @ c.T).astype(np.float32)
    codes = documented_origin_names(any((o == ORIGIN_FLAGGED).any() for o in origins))
    origin = np.concatenate(origins, axis=1).astype(np.float32)
    rate = float(sources[0].rate)
    first_frame = int(sources[0].first_frame)
    exact = {
        "algorithm_version": ALGORITHM_VERSION,
        "rate": rate,
        "frames": n_frames,
        "first_frame": first_frame,
        "points": list(names),
        "point_kinds": list(kinds),
        "length_unit": "m",
        "axes": ("+Y up; X = lab x, Y = lab z, Z = -lab y" if np.array_equal(c, LAB_TO_Y_UP)
                 else "lab_to_export applied"),
        "lab_to_export": c.tolist(),
        "rows": "frames, from frame 0 at the top",
        "columns": "points: joints in skeleton order, then markers",
        "channels": {"R": "x", "G": "y", "B": "z", "A": "1 (opaque)", ORIGIN_CHANNEL: "origin code"},
        "origin_codes": {str(k): v for k, v in codes.items()},
    }
    attributes = {
        "rate": rate,
        "frames": n_frames,
        "first_frame": first_frame,
        "points": list(names),
        "point_kinds": list(kinds),
        "length_unit": "m",
        "axes": exact["axes"],
        "lab_to_export": " ".join(repr(float(v)) for v in c.reshape(-1)),
        "origin_codes": ", ".join(f"{k}={v}" for k, v in codes.items()),
        "metadata": json.dumps(exact, sort_keys=True),
        "provenance": json.dumps(provenance or {}, sort_keys=True, allow_nan=False),
    }
    return MotionTexture(xyz, origin, tuple(names), tuple(kinds), attributes)


def write_texture(texture: MotionTexture, path: Path, *, num_threads: int = 1) -> None:
    """Write ``texture`` to ``path`` as a scanline EXR (ZIP, float32 RGBA and origin)."""
    header: dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update({PREFIX + k: v for k, v in texture.attributes.items()})
    # Each channel a contiguous copy: the bindings misread strided views.
    channels = {name: np.ascontiguousarray(texture.xyz[..., k], dtype=np.float32) for k, name in enumerate("RGB")}
    channels["A"] = np.ones(texture.origin.shape, dtype=np.float32)
    channels[ORIGIN_CHANNEL] = np.ascontiguousarray(texture.origin, dtype=np.float32)
    with OpenEXR.File(header, channels, num_threads=num_threads) as exr:
        exr.write(str(path))


def write_exr(
    motion: MotionResult | None,
    path: Path,
    *,
    markers: MarkerSamples | None = None,
    provenance: dict[str, Any] | None = None,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
    num_threads: int = 1,
) -> dict[str, Any]:
    """Write the motion texture of ``motion`` and ``markers``; returns its exact metadata."""
    texture = motion_texture(motion, markers, provenance=provenance, lab_to_export=lab_to_export)
    write_texture(texture, Path(path), num_threads=num_threads)
    return json.loads(texture.attributes["metadata"])


def read_texture(path: Path) -> MotionTexture:
    """Read a motion texture written by :func:`write_texture`."""
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        # Copy out before the file closes: its header and pixels do not outlive it.
        attributes = {k[len(PREFIX) :]: v for k, v in exr.header().items() if k.startswith(PREFIX)}
        channels = exr.channels()
        xyz = np.stack([np.array(channels[c].pixels) for c in "RGB"], axis=-1)
        origin = np.array(channels[ORIGIN_CHANNEL].pixels)
    return MotionTexture(
        xyz=xyz,
        origin=origin,
        names=tuple(attributes["points"]),
        kinds=tuple(attributes["point_kinds"]),
        attributes=attributes,
    )
