"""Gap filling: every missing marker sample filled by a named method, or left missing.

Positions are float64 ``(n_frames, n_points, 3)`` in metres, lab frame, NaN where a
sample is missing. Each filled sample gets the origin code of the method that produced
it (``schemas.conventions``): 1 linear, 2 spline, 3 rigid-3, 4 rigid-LS, 5 PCA,
6 combined (a weighted blend of several methods); 0 stays measured and 255 marks a
sample left missing. Measured samples are returned bit-identical.

Flagged samples (``ORIGIN_FLAGGED``, 254: the recorder flagged them invalid and ingest
admitted their coordinates) are missing to the fillers: given the ``origin`` codes, only
samples coded measured are read, a flagged sample is a gap like any other, and a fill
over it gets its method's code. One left unfilled keeps the recorder's coordinates and
its code 254, so the archive still shows what the recorder stored there.

Methods
    ``linear``, ``spline``
        Interpolation along the marker's own path; interior gaps only, each with a
        maximum gap length.
    ``rigid3``
        The founding paper's dummy marker: a local frame from the three neighbours that
        move most rigidly with the marker (least variation of distances over the trial
        and the static reference), the marker's local coordinates carried across the gap
        from both edges, the frame rebuilt in every frame.
    ``rigid_ls``
        The same with a weighted least-squares (Kabsch) frame over more neighbours.
    ``pca``
        Marker intercorrelations from a principal component analysis of the trial
        (after Gløersen and Federolf 2016), joined to the measured path at both ends.
    ``auto``
        Flicker (gaps up to ``auto_short_gap_s``) is bridged by a cubic through two
        samples either side, in bulk. For a longer gap the interpolating spline and the
        rigid fit are computed; where the gap is up to ``auto_agreement_max_gap_s``
        and the two agree within ``auto_agreement_m`` only they (and up to
        ``auto_linear_max_gap_s`` the straight line) are weighed. Otherwise every
        applicable method (also the line for short gaps, and from ``auto_long_gap_s`` on
        the dummy marker and both PCAs) is. Each is run on artificial gaps of the same
        length cut from the marker's own measured frames next to the real gap, and its
        error measured at ``auto_validation_rows`` frames spread over each. A
        candidate's expected error is that validated error, or more where its fill of
        the real gap breaks the marker's distances to its tightest neighbours (a lower
        bound on its error).
        The best, or an inverse-variance blend of those close to the best, is used;
        the gap is left missing, with the reason in the record, when even the best is
        expected to be worse than a limit that grows with the gap's length
        (``auto_max_expected_error_per_s_m``, between ``auto_min_expected_error_m`` and
        ``auto_max_expected_error_m``).

Gaps that touch either end of the trial cannot be interpolated; they are filled only by
rigid methods from tightly rigid neighbours, and only up to ``edge_max_gap_s``.
With fewer than three usable neighbours the rigid methods do not fill.

Every tunable has a default in ``DEFAULT_PARAMETERS`` and is passed to ``fill_gaps`` by
its flat name (``rigid_carry``, ``auto_blend_within``); inside, they are typed settings,
one group per method (``settings``).

Inside the package, each method is one module holding its maths and its per-gap filler
(``linear``, ``spline``, ``rigid`` for ``rigid3`` and ``rigid_ls``, ``pca``, and
``rigid_pca``, the PCA of local coordinates in the rigid neighbours' frame that ``auto``
weighs); ``neighbours`` chooses rigid neighbours, ``frames`` builds their local frames;
``auto`` fills a trial from ``auto_candidates``, ``auto_validation`` and
``auto_decision``, after ``flicker``. Only the names below are for use outside.
"""

from tasks.gapfill.fill import METHODS, fill_gaps, fill_gaps_with_report
from tasks.gapfill.gaps import Gap, find_gaps
from tasks.gapfill.neighbours import distance_spread, rigid_triplets
from tasks.gapfill.settings import DEFAULT_PARAMETERS
from tasks.gapfill.version import ALGORITHM_VERSION

__all__ = [
    "ALGORITHM_VERSION",
    "DEFAULT_PARAMETERS",
    "METHODS",
    "Gap",
    "distance_spread",
    "fill_gaps",
    "fill_gaps_with_report",
    "find_gaps",
    "rigid_triplets",
]
