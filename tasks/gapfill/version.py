"""The gap filler's algorithm version: a change of any fill bumps it."""

# 1.3.0: where the spline and the rigid fit agree, the two are validated and chosen or
# blended, no longer averaged unvalidated; the straight line is a candidate for gaps up
# to 0.25 s (noisy markers); every candidate's validation error is measured at a few
# frames spread over each artificial gap; the PCA's shrinkage is undone with a capped
# gain (min_resolved), not a near-singular solve that magnified rounding 1e6 times.
ALGORITHM_VERSION = "1.3.0"
