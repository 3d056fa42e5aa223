"""The declared thresholds of the QC verdict: pass, warn or fail per capture.

Each measure is a number the pipeline computes for every processed capture; a capture
passes a measure at or below its ``warn_above``, warns above it, fails above
``fail_above``. The capture's verdict is its worst measure's; a measure that could not
be taken (no solved skeleton, no gap filling) is named in the reasons and judges
nothing. Shares and runs count the markers on the body only, not unlabelled
trajectories nor a modelling package's virtual points (``schemas.point_groups``).
The values were chosen on generated sessions (clean and occluded) and the
real files of the test corpus; the README's conventions table lists them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

# A new value or measure here is a new QC output: the report stage's version says so.
QC_THRESHOLDS_VERSION: Final = "1"
VERDICTS: Final = ("pass", "warn", "fail")


@dataclass(frozen=True)
class QCThreshold:
    """One measure's limits: ``warn_above`` < ``fail_above``, in ``unit``."""

    measure: str
    label: str
    unit: str
    warn_above: float
    fail_above: float

    def __post_init__(self) -> None:
        if not self.warn_above < self.fail_above:
            raise ValueError(f"{self.measure}: warn_above must be below fail_above")


QC_THRESHOLDS: Final[tuple[QCThreshold, ...]] = (
    # Markers predicted from the solved skeleton against the measured ones, median over
    # frames: a few mm is soft tissue and marker placement (generated takes 1 mm, the
    # real files of the corpus 1.6-7.4 mm); beyond a centimetre the skeleton does not
    # fit its markers (mislabels, a wrong marker set).
    QCThreshold("marker_rms_median_mm", "median marker RMS", "mm", 10.0, 25.0),
    # The largest range over the trial of one solved bone's length: the solver keeps
    # rigid bones exact, so this is the hips and shoulders moving in their sockets,
    # a few mm in a clean solve (10-12 mm on the corpus's Vicon and HDM05 takes); the
    # sparse CMU set's shoulders swing 70 mm, which is worth a look, not a refusal.
    QCThreshold("bone_length_swing_mm", "largest bone-length swing", "mm", 20.0, 80.0),
    # Marker samples that are gap-filled rather than measured (1-2 % on generated
    # occluded takes; a BTS take with many one-frame dropouts 19 %).
    QCThreshold("filled_percent", "share of body-marker samples filled", "%", 5.0, 25.0),
    # The longest run of filled samples on one marker: beyond two seconds a fill is a
    # reconstruction of movement nobody measured, worth a look (the demo's occluded
    # takes fill 1-3.3 s, the real corpus's longest fill is 0.75 s).
    QCThreshold("longest_fill_s", "longest filled run on one body marker", "s", 2.0, 5.0),
    # Samples still missing after gap filling (or flagged by the recorder, never
    # measured): the Codamotion take keeps 25 % of its samples open.
    QCThreshold("unfilled_percent", "share of body-marker samples left missing", "%", 2.0, 20.0),
)
QC_THRESHOLD_BY_MEASURE: Final[dict[str, QCThreshold]] = {t.measure: t for t in QC_THRESHOLDS}
