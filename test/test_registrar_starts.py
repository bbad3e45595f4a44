"""Tests of ropnet_core.registration: the caller's initial guess, the extra ICP starts around
the network's estimate, and every start scored beside it (the identity, the initial guess).
"""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform as transform
from registrar_doubles import (
    DEGENERACY_CONFIG,
    DEGENERATE,
    NO_STARTS,
    ONE_START,
    STARTS_ONLY,
    FixedNetwork,
    IcpNetwork,
    candidate_kinds,
    network_at,
    stage,
)
from synthetic_scenes import errors, partial_noisy_pair

from ropnet_core.errors import InputError
from ropnet_core.registration import Registrar, RegistrarConfig
from ropnet_core.registration.config import config_from_dotted, replace_dotted
from ropnet_core.registration.scoring import ScoredPair
from ropnet_core.registration.starts import StartsStage, start_candidates

# ------------------------------------------------------------------------------------------
# A caller's initial guess (the tracker's motion prior)


def test_initial_guess_is_refined_when_it_fits_better_than_the_network(scan_pair):
    source, target, T_gt = scan_pair
    network = FixedNetwork(transform((0, 0, 120), (0.4, 0, 0)))  # far beyond ICP's basin
    registrar = Registrar(ONE_START, model=network)
    alone = registrar.register(source, target)
    guess = T_gt @ transform((0.5, -0.5, 1.0), (0.03, -0.02, 0.0))
    helped = registrar.register(source, target, initial=guess)
    assert alone.start == 'network' and errors(alone.T_target_source, T_gt)[0] > 10.0
    assert helped.start == 'initial' and helped.valid
    assert errors(helped.T_target_source, T_gt)[0] < 0.3
    # T_coarse stays the network's estimate.
    np.testing.assert_allclose(helped.T_coarse, alone.T_coarse, atol=1e-12)


def test_a_worse_initial_guess_does_not_override_a_good_network(scan_pair):
    source, target, T_gt = scan_pair
    registrar = Registrar(RegistrarConfig(), model=IcpNetwork())
    wrong = transform((0, 0, -30), (1.0, 1.0, 0.0))
    registration = registrar.register(source, target, initial=wrong)
    assert registration.start == 'network' and registration.valid
    assert errors(registration.T_target_source, T_gt)[0] < 0.3


def test_initial_guess_rescues_a_broken_network_output(scan_pair):
    source, target, T_gt = scan_pair
    registrar = Registrar(RegistrarConfig(), model=FixedNetwork(np.full((4, 4), np.nan)))
    registration = registrar.register(source, target, initial=T_gt)
    assert registration.start == 'initial' and registration.valid
    np.testing.assert_array_equal(registration.T_coarse, np.eye(4))
    assert errors(registration.T_target_source, T_gt)[0] < 0.3


@pytest.mark.parametrize(
    'initial', [np.full((4, 4), np.nan), np.diag([2.0, 2.0, 2.0, 1.0]), np.eye(3)]
)
def test_bad_initial_guesses_are_refused(scan_pair, initial):
    source, target, _ = scan_pair
    registrar = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    with pytest.raises(InputError, match='initial must be a finite'):
        registrar.register(source, target, initial=initial)


# ------------------------------------------------------------------------------------------
# Extra ICP starts around the network's estimate


def test_extra_starts_recover_an_estimate_outside_icps_basin():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    off = T_gt @ transform((28 / np.sqrt(3),) * 3, (0.0, 0.0, 0.0))  # 28 deg off
    network = network_at(probe, src, tgt, off)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    helped = Registrar(ONE_START, model=network).register(src, tgt)
    assert errors(alone.T_coarse, T_gt)[0] == pytest.approx(28.0, abs=1e-3)
    assert errors(alone.T_target_source, T_gt)[0] > 10.0 and not alone.restarted
    assert not alone.valid  # the wrong basin explains too little of the source
    assert helped.restarted and helped.valid and helped.start == 'network'
    assert errors(helped.T_target_source, T_gt)[0] < 1.0
    assert helped.fitness > alone.fitness
    np.testing.assert_allclose(helped.T_coarse, alone.T_coarse, atol=1e-12)


def test_extra_starts_leave_a_solved_pair_exactly_as_it_was(scan_pair):
    source, target, T_gt = scan_pair
    single = Registrar(NO_STARTS, model=IcpNetwork()).register(source, target)
    multi = Registrar(RegistrarConfig(), model=IcpNetwork()).register(source, target)
    assert not multi.restarted and multi.valid
    np.testing.assert_array_equal(multi.T_target_source, single.T_target_source)
    assert errors(multi.T_target_source, T_gt)[0] < 0.1


def test_a_start_that_slides_beyond_reach_is_discarded():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((28 / np.sqrt(3),) * 3, (0, 0, 0)))
    # The start that finds the right basin ends about 28 deg from the network's estimate: out
    # of a 15 deg reach, so no candidate is that far and the pair stays unsolved.
    registrar = Registrar(
        config_from_dotted({'starts.reach_deg': 15.0, 'starts.turn_candidates': 0}), model=network
    )
    near = registrar.register(src, tgt)
    pair = ScoredPair.of(src, tgt, registrar.config)
    candidates, _, _ = start_candidates(pair, near.T_coarse, turns=False)
    assert len(candidates) and all(errors(c, near.T_coarse)[0] <= 15.0 for c in candidates)


def test_a_tight_gate_keeps_an_estimate_that_the_wide_gate_drags_away():
    # A bowl seen from two sides, the network within 4 deg: ICP's wide first gate matches the
    # rims that do not overlap and slides 12 deg off; the same ICP with a gate of 3 voxels
    # stays in the basin, explains more of the pair and replaces it.
    source, target, T_gt = partial_noisy_pair('bowl', 0)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((3.0, -2.0, 2.0), (0.01, 0.0, 0.0)))
    wide = Registrar(NO_STARTS, model=network).register(src, tgt)
    tight = Registrar(
        replace_dotted(NO_STARTS, {'starts.tight_corr_voxels': 3.0}), model=network
    ).register(src, tgt)
    assert errors(wide.T_coarse, T_gt)[0] < 4.5
    assert errors(wide.T_target_source, T_gt)[0] > 10.0 and wide.candidate == 'first'
    assert errors(tight.T_target_source, T_gt)[0] < 2.0
    # (Valid or not: a bowl leaves the turn about its axis nearly unconstrained.)
    assert tight.candidate == 'tight' and tight.restarted


def test_a_tight_gate_equal_to_the_wide_one_is_not_run_again():
    # The same gate refines the same start to the same pose: no second ICP, and the result is
    # the one without the tight-gate ICP.
    source, target, T_gt = partial_noisy_pair('bowl', 0)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((3.0, -2.0, 2.0), (0.01, 0.0, 0.0)))
    same = replace_dotted(
        NO_STARTS, {'starts.tight_corr_voxels': NO_STARTS.refine.max_corr_voxels}
    )
    repeated = Registrar(same, model=network).register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert candidate_kinds(repeated) == [] and repeated.candidate == 'first'
    assert not stage(repeated, 'starts').ran
    np.testing.assert_array_equal(repeated.T_target_source, alone.T_target_source)
    tight = Registrar(
        replace_dotted(NO_STARTS, {'starts.tight_corr_voxels': 3.0}), model=network
    ).register(src, tgt)
    assert candidate_kinds(tight) == ['tight'] and stage(tight, 'starts').ran


def test_the_drift_penalty_keeps_a_distant_start_from_winning_on_a_small_gain():
    # The 28 deg case the near starts solve: charged per degree the winner lies from the
    # network's estimate, a gain in fitness below 28 x the penalty no longer replaces ICP's
    # result from the first estimate, which is then returned exactly as without extra starts.
    # (Far turns are priced by their own margin instead, so they are off here.)
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((28 / np.sqrt(3),) * 3, (0, 0, 0)))
    plain = replace_dotted(STARTS_ONLY, {'starts.turn_candidates': 0})
    helped = Registrar(
        replace_dotted(plain, {'refine.drift_penalty': 0.001}), model=network
    ).register(src, tgt)
    held = Registrar(
        replace_dotted(plain, {'refine.drift_penalty': 0.05}), model=network
    ).register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert helped.restarted and helped.candidate == 'near'
    assert errors(helped.T_target_source, T_gt)[0] < 1.0
    assert not held.restarted and held.candidate == 'first'
    np.testing.assert_array_equal(held.T_target_source, alone.T_target_source)


class GivenStarts(StartsStage):
    """The starts stage with its multi-start search replaced by given candidates: the
    comparison rules are the stage's own."""

    def __init__(self, near: np.ndarray, far: np.ndarray, far_fitness: np.ndarray) -> None:
        self.given = (near, far, far_fitness)

    def candidates(self, pair, T, turns):
        return self.given


def with_starts(registrar: Registrar, near, far=None, far_fitness=None) -> Registrar:
    """``registrar`` with :class:`GivenStarts` as its starts stage."""
    far = np.zeros((0, 4, 4)) if far is None else far
    far_fitness = np.zeros(len(far)) if far_fitness is None else far_fitness
    assert registrar.stages[0].name == 'starts'
    registrar.stages[0] = GivenStarts(near, far, far_fitness)
    return registrar


def test_the_candidate_that_fits_best_once_converged_wins():
    # The multi-start stage ranks a wrong pose first and a pose near the truth second: each
    # is refined to convergence, and the converged one that explains most of the pair is kept.
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    off = T_gt @ transform((28 / np.sqrt(3),) * 3, (0.0, 0.0, 0.0))
    wrong = T_gt @ transform((0.0, 0.0, 60.0), (0.0, 0.1, 0.0))
    close = T_gt @ transform((2.0, -2.0, 1.0), (0.01, 0.0, 0.0))
    ranked = np.stack([wrong, close])
    network = network_at(probe, src, tgt, off)
    chosen = with_starts(Registrar(STARTS_ONLY, model=network), ranked).register(src, tgt)
    assert chosen.restarted and chosen.valid and chosen.candidate == 'near'
    assert errors(chosen.T_target_source, T_gt)[0] < 1.0
    tried = stage(chosen, 'starts').candidates
    assert [c.kind for c in tried] == ['near', 'near'] and [c.won for c in tried] == [False, True]
    assert tried[1].score > tried[0].score
    # A candidate that explains no more of the pair than the first estimate changes nothing.
    kept = with_starts(Registrar(STARTS_ONLY, model=network), ranked[:1]).register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert not kept.restarted and candidate_kinds(kept) == ['near']
    np.testing.assert_array_equal(kept.T_target_source, alone.T_target_source)


def test_a_far_turn_recovers_a_gear_turned_by_about_a_tooth():
    # A network off by 45 deg about the gear's axis: out of the near starts' reach, so ICP
    # stays in a wrong basin; one of the turns about the target's principal axes finds the
    # right one, which explains far more of the pair.
    source, target, T_gt = partial_noisy_pair('gear', 1)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((0.0, 0.0, 45.0), (0.0, 0.0, 0.0)))
    near_only = Registrar(
        replace_dotted(STARTS_ONLY, {'starts.turn_candidates': 0}), model=network
    ).register(src, tgt)
    turned = Registrar(STARTS_ONLY, model=network).register(src, tgt)
    assert errors(near_only.T_target_source, T_gt)[0] > 20.0 and not near_only.valid
    assert errors(turned.T_target_source, T_gt)[0] < 1.0
    assert turned.valid and turned.restarted
    assert turned.fitness > near_only.fitness + 0.2


def test_a_far_candidate_must_beat_the_estimate_by_the_turn_margin():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(ONE_START, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((28 / np.sqrt(3),) * 3, (0, 0, 0)))
    close = T_gt @ transform((2.0, -2.0, 1.0), (0.01, 0.0, 0.0))
    none = np.zeros((0, 4, 4))
    taken = with_starts(Registrar(STARTS_ONLY, model=network), none, close[None], np.ones(1))
    taken = taken.register(src, tgt)
    assert taken.restarted and taken.candidate == 'far'
    assert errors(taken.T_target_source, T_gt)[0] < 1.0
    # No gain in fitness can exceed 1: the far candidate never wins, nothing changes.
    strict = replace_dotted(STARTS_ONLY, {'starts.turn_margin': 1.0})
    refused = with_starts(Registrar(strict, model=network), none, close[None], np.ones(1))
    refused = refused.register(src, tgt)
    alone = Registrar(NO_STARTS, model=network).register(src, tgt)
    assert not refused.restarted and candidate_kinds(refused) == ['far']
    np.testing.assert_array_equal(refused.T_target_source, alone.T_target_source)
    # One that fitted far worse after the multi-start stage is not even refined.
    skipped = with_starts(Registrar(STARTS_ONLY, model=network), none, close[None], np.zeros(1))
    skipped = skipped.register(src, tgt)
    (far,) = stage(skipped, 'starts').candidates
    assert far.kind == 'far' and not far.won and np.isnan(far.score) and np.isnan(far.fitness)
    assert not skipped.restarted
    np.testing.assert_array_equal(skipped.T_target_source, alone.T_target_source)


@pytest.mark.parametrize('scene', DEGENERATE)
def test_no_far_turns_on_degenerate_geometry(scene):
    # Every turn about a sphere's centre or along a corridor fits: far starts would only let
    # the pose jump, so the multi-start stage runs the near ones alone.
    rng = np.random.default_rng(7)
    target, source = DEGENERATE[scene](rng), DEGENERATE[scene](rng)
    registration = Registrar(
        config_from_dotted({'refine.fallback_below_fitness': 1.0, **DEGENERACY_CONFIG}),
        model=FixedNetwork(np.eye(4)),
    ).register(source, target)
    starts = stage(registration, 'starts')
    assert starts.ran and 'no far turns' in starts.note
    assert 'far' not in candidate_kinds(registration)


def test_extra_starts_run_only_when_the_first_refinement_fits_poorly(scan_pair):
    source, target, _ = scan_pair
    fits = Registrar(ONE_START, model=IcpNetwork()).register(source, target)
    assert fits.fitness >= ONE_START.refine.fallback_below_fitness
    assert not stage(fits, 'starts').ran and candidate_kinds(fits) == []
    always = Registrar(
        config_from_dotted(
            {
                'refine.all_starts': False,
                'refine.fallback_below_fitness': 1.0,
                'refine.fallback_below_quality': 1.0,
            }
        ),
        model=IcpNetwork(),
    ).register(source, target)
    assert stage(always, 'starts').ran and 'near' in candidate_kinds(always)
    assert not always.restarted


# ------------------------------------------------------------------------------------------
# Every start scored: the identity and the caller's initial beside the network's estimate


def test_a_network_estimate_never_leaves_a_result_worse_than_the_identity():
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    # The pair already aligned as given, and a network 60 deg off: the identity must win.
    aligned = np.concatenate(
        [source[:, :3] @ T_gt[:3, :3].T + T_gt[:3, 3], source[:, 3:] @ T_gt[:3, :3].T], axis=1
    )
    probe = Registrar(NO_STARTS, model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(aligned), probe.prepare(target)
    wrong = network_at(probe, src, tgt, transform((60 / np.sqrt(3),) * 3, (0.0, 0.0, 0.0)))
    plain = Registrar(NO_STARTS, model=wrong).register(src, tgt)
    scored = Registrar(replace_dotted(NO_STARTS, {'refine.all_starts': True}), model=wrong)
    result = scored.register(src, tgt)
    assert errors(plain.T_target_source, np.eye(4))[0] > 20.0
    assert result.start == 'identity' and result.valid
    rotation, translation = errors(result.T_target_source, np.eye(4))
    assert rotation < 1.0 and translation < 0.02
    other = stage(result, 'other_starts')
    assert [c.kind for c in other.candidates] == ['identity'] and other.candidates[0].won
    assert errors(result.T_coarse, np.eye(4))[0] == pytest.approx(60.0, abs=1e-3)


def test_a_broken_network_still_registers_from_the_identity():
    source, _, _ = partial_noisy_pair('sofa', 3)
    registration = Registrar(
        RegistrarConfig(), model=FixedNetwork(np.full((4, 4), np.nan))
    ).register(source, source)
    assert registration.start == 'identity'
    assert np.isfinite(registration.T_target_source).all()
    assert errors(registration.T_target_source, np.eye(4))[0] < 0.5
