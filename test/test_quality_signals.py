"""The quality signals that tell an ambiguous or weakly constrained registration from a sure
one: the rival gap (a candidate that ended elsewhere explaining the pair as well) and the
translation standard deviation against the tolerance."""

from __future__ import annotations

import numpy as np
import pytest
from icp_double import make_transform as transform
from registrar_doubles import FixedNetwork, network_at, stage
from synthetic_scenes import room

from ropnet_core.registration import CandidateTrace, Registrar, StageTrace
from ropnet_core.registration.quality import quality_signals

EXTENT_M = 1.0  # translation tolerance 2 cm


def signals(trace, information=None, explained=0.8, T=None):
    """The signals of a result at ``T`` (identity) explaining ``explained`` of the pair."""
    return quality_signals(
        fitness=explained,
        reverse_fitness=explained,
        rmse_voxels=0.3,
        rmse_m=0.003,
        information=np.eye(6) * 1e6 if information is None else information,
        T=np.eye(4) if T is None else T,
        T_coarse=np.eye(4),
        condition_ratio=0.5,
        network_overlap=0.7,
        candidate='first',
        start='network',
        trace=trace,
        extent_m=EXTENT_M,
    )


def candidate(T: np.ndarray, explained: float, won: bool = False) -> list[StageTrace]:
    """The trace of a first refinement at the identity explaining 0.8 and one more candidate
    refined to ``T``."""
    first = CandidateTrace('network', 0.8, 0.8, 0.8, True, T=np.eye(4))
    other = CandidateTrace('near', explained, explained, explained, won, T=T)
    return [StageTrace('refine', candidates=(first,)), StageTrace('starts', candidates=(other,))]


def test_a_loser_that_converged_to_the_result_is_no_rival():
    same = transform((0.2, 0.0, 0.0), (0.001, 0.0, 0.0))  # 0.2 deg, 1 mm: within tolerance
    assert signals(candidate(same, 0.8)).rival_gap == 0.5
    # The runner-up gap does not tell the two apart: a loser explaining as much closes it.
    assert signals(candidate(same, 0.8)).runner_up_gap == pytest.approx(0.0)


@pytest.mark.parametrize(
    'elsewhere',
    [transform((0.0, 0.0, 10.0), (0.0, 0.0, 0.0)), transform((0.0, 0.0, 0.0), (0.05, 0, 0))],
    ids=['turned 10 deg', 'moved 5 cm'],
)
def test_a_candidate_elsewhere_that_explains_as_much_closes_the_rival_gap(elsewhere):
    assert signals(candidate(elsewhere, 0.79)).rival_gap == pytest.approx(0.01)
    assert signals(candidate(elsewhere, 0.5)).rival_gap == pytest.approx(0.3)
    # Displaced winners count too: a pose that once led and was beaten is a rival.
    assert signals(candidate(elsewhere, 0.85, won=True)).rival_gap == pytest.approx(-0.05)


def test_nothing_compared_confirms_nothing():
    first = StageTrace(
        'refine', candidates=(CandidateTrace('network', 0.8, 0.8, 0.8, True, T=np.eye(4)),)
    )
    unrefined = StageTrace('starts', candidates=(CandidateTrace('far', note='too far behind'),))
    assert signals([first, unrefined]).rival_gap == 0.0
    assert signals([]).rival_gap == 0.0  # refinement off


def test_the_translation_std_grows_along_an_unconstrained_direction():
    firm = np.eye(6) * 1e6  # rmse 3 mm: std 3 um, far inside the 2 cm tolerance
    corridor = firm.copy()
    corridor[0, 0] = 1e-2  # motion along x barely measured: std 3 cm
    assert signals([], firm).log_translation_std == pytest.approx(np.log10(3e-6 / 0.02))
    assert signals([], corridor).log_translation_std == pytest.approx(np.log10(0.03 / 0.02))
    assert signals([], np.zeros((6, 6))).log_translation_std == 3.0


def test_every_refined_candidate_of_a_registration_carries_its_pose():
    T_gt = transform((2.0, -3.0, 8.0), (0.3, -0.2, 0.1))
    target = room(8000, seed=1)
    source = (room(8000, seed=2) - T_gt[:3, 3]) @ T_gt[:3, :3]
    probe = Registrar(model=FixedNetwork(np.eye(4)))
    network = network_at(probe, probe.prepare(source), probe.prepare(target), T_gt)
    registration = Registrar(model=network).register(source, target)
    first = stage(registration, 'refine').candidates
    assert [c.kind for c in first] == ['network']
    assert first[0].won and first[0].T.shape == (4, 4)
    if registration.candidate == 'first':  # the result is the refined pose, made a rotation
        np.testing.assert_allclose(first[0].T, registration.T_target_source, atol=1e-4)
    others = stage(registration, 'other_starts').candidates
    assert {c.kind for c in others} == {'identity'}
    assert all(c.T is not None and np.isfinite(c.T).all() for c in others)
    assert registration.quality_signals.rival_gap <= 0.5
