"""Validation stage: is the registration usable?

A registration is valid when the network's overlap scores are finite, enough of the source lands
on the target (``validation.min_fitness``) and the matched geometry constrains all six degrees
of freedom (``validation.min_condition_ratio``), and its calibrated quality, the probability
that it is within tolerance (:mod:`.quality`), reaches ``validation.min_quality``. The hard
checks come first, so that nothing structurally broken is valid and the reason names the check
that failed. The condition check exists because an ill-posed scene (a single plane, a corridor,
the inside of a sphere) fits with high fitness whatever the estimate does along the directions
it cannot see (docs/hardening.md).
"""

from __future__ import annotations

from ropnet_core.registration.config import ValidationConfig

__all__ = ['NOT_RIGID', 'invalid_reason']

NOT_RIGID = 'the network returned a non-finite or non-rigid transform'
"""The reason of a registration with neither a rigid network estimate nor an initial guess."""


def invalid_reason(
    config: ValidationConfig,
    *,
    overlap_finite: bool,
    fitness: float,
    condition_ratio: float,
    fitness_dist_m: float,
    quality: float = 1.0,
    min_quality: float = 0.0,
) -> str:
    """Why the registration is invalid; '' when it is valid.

    Args:
        config: the validation section.
        overlap_finite: whether the network's overlap scores were all finite.
        fitness: the source's inlier fraction at the returned transform.
        condition_ratio: smallest / largest eigenvalue of the information matrix there.
        fitness_dist_m: the inlier distance (m), for the message.
        quality: the registration's calibrated quality in [0, 1].
        min_quality: the smallest valid quality (``validation.min_quality`` resolved).
    """
    if not overlap_finite:
        return 'the network returned non-finite overlap scores'
    if fitness < config.min_fitness:
        return (
            f'fitness {fitness:.3f} < min_fitness {config.min_fitness} '
            f'(inliers within {fitness_dist_m:.3g} m)'
        )
    if condition_ratio < config.min_condition_ratio:
        return (
            f'degenerate geometry: the matched surfaces leave a motion unconstrained '
            f'(plane, corridor, sphere?), condition ratio {condition_ratio:.2g} < '
            f'min_condition_ratio {config.min_condition_ratio}'
        )
    if quality < min_quality:
        return f'quality {quality:.3f} < validation.min_quality {min_quality:.3g}'
    return ''
