"""Which of a capture's marker points are markers on the body, which are trajectories
the recorder left unlabelled, and which are virtual points a modelling package computed.

C3D files written after modelling (Vicon Nexus with Plug-in Gait, for one) keep the
model's points among the markers, not in POINT:ANGLES and the like: each segment's
origin, anterior, lateral and proximal points (``PELO``, ``LFEA``), joint centres
(``LHJC``), the centre of mass, and the axes of custom models (``AXISXPelvis``,
``ORIGINPelvis``). They are computed, never measured, so the QC page shows them apart
and the QC verdict does not count them; unlabelled trajectories (Vicon's ``*115``) are
kept apart for the same reason: they belong to no marker.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Final

MARKER: Final = "marker"
UNLABELLED: Final = "unlabelled"
VIRTUAL: Final = "virtual"
GROUPS: Final = (MARKER, UNLABELLED, VIRTUAL)
GROUP_TITLES: Final[dict[str, str]] = {
    MARKER: "markers",
    UNLABELLED: "unlabelled trajectories (no marker name)",
    VIRTUAL: "virtual points computed by a modelling package (not measured)",
}

_UNLABELLED = re.compile(r"\*\d+")
# Plug-in Gait's segment points: a segment code and O, A, L or P.
_SEGMENT_POINT = re.compile(r"(PEL|HED|TRX|CSPN|[LR](FE|TI|FO|TO|CL|HU|RA|HN))[OALP]")
_MODEL_POINT = re.compile(r"[LR]?[A-Za-z]*JC\d*|CentreOfMass(Floor)?|(AXIS[XYZ]|ORIGIN)[A-Z]\w*")


def point_group(label: str) -> str:
    """:data:`MARKER`, :data:`UNLABELLED` or :data:`VIRTUAL` for one point label."""
    if _UNLABELLED.fullmatch(label):
        return UNLABELLED
    if _SEGMENT_POINT.fullmatch(label) or _MODEL_POINT.fullmatch(label):
        return VIRTUAL
    return MARKER


def body_marker_mask(labels: Sequence[str]) -> list[bool]:
    """Per label, whether it is a marker on the body (neither unlabelled nor virtual)."""
    return [point_group(label) == MARKER for label in labels]
