"""Tests of ropnet_core.registration: the last candidates (the network on turned copies of the
source, the feature candidate) and the trace of the stages.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from icp_double import make_transform as transform
from registrar_doubles import (
    NO_STARTS,
    ONE_START,
    FixedNetwork,
    IcpNetwork,
    constant_quality,
    network_at,
    network_output,
    stage,
)
from synthetic_scenes import errors, partial_noisy_pair
from torch import nn

from ropnet_core.geometry import weighted_kabsch
from ropnet_core.model import ROPNetOutput
from ropnet_core.registration import Registrar, RegistrarConfig, format_trace
from ropnet_core.registration.config import config_from_dotted, replace_dotted
from ropnet_core.registration.features import cloud_features

# ------------------------------------------------------------------------------------------
# The network on turned copies of the source

NETWORK_TURNS_ONLY = replace_dotted(NO_STARTS, {'network_turns.count': 6})
"""ICP from the first estimate, then the network on turned copies of the source; nothing else."""


class UndoingNetwork(nn.Module):
    """Returns ``T`` for the first source it sees and, for a rigidly moved copy ``A x`` of
    it (same points, same order), ``T A^-1``: the estimate a perfect network would give."""

    def __init__(self, T: np.ndarray) -> None:
        super().__init__()
        self.T = torch.as_tensor(T, dtype=torch.float64)
        self.first: torch.Tensor | None = None
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, src, tgt, num_iters=None, target_overlap=True) -> ROPNetOutput:
        self.calls.append((src.clone(), tgt.clone()))
        if self.first is None:
            self.first = src[0, :, :3].double()
        copies = src[..., :3].double()
        back_r, back_t = weighted_kabsch(copies, self.first.expand_as(copies))  # A^-1
        back = torch.eye(4, dtype=torch.float64).repeat(len(src), 1, 1)
        back[:, :3, :3], back[:, :3, 3] = back_r, back_t
        out = network_output(np.eye(4), src.shape[1], tgt.shape[1])
        return dataclasses.replace(out, T_target_source=(self.T @ back).float())


def test_turned_copies_undo_their_turn_exactly(scan_pair):
    source, target, _ = scan_pair
    T_network = transform((4.0, -3.0, 2.0), (0.05, 0.02, -0.01))
    network = UndoingNetwork(T_network)
    registrar = Registrar(
        config_from_dotted({'network_turns.count': 4, 'network_turns.angle_deg': 30.0}),
        model=network,
    )
    src, tgt = registrar.prepare(source), registrar.prepare(target)
    first = registrar.register(src, tgt)
    estimates = registrar.network.turn_estimates(src, tgt, 4, 30.0)
    (src0, tgt0), (copies, targets) = network.calls[0], network.calls[-1]
    # One batch of copies against the one target, which the network shares between them.
    assert copies.shape == (4, *src0.shape[1:])
    torch.testing.assert_close(targets, tgt0, rtol=0, atol=0)
    centroid = src0[0, :, :3].double().mean(dim=0)
    for turned_copy in copies.double():
        # Each copy is the sample turned by 30 deg about its centroid, normals with it.
        rot, trans = weighted_kabsch(src0[:, :, :3].double(), turned_copy[None, :, :3])
        angle = np.degrees(np.arccos(np.clip((torch.trace(rot[0]).item() - 1) / 2, -1, 1)))
        assert angle == pytest.approx(30.0, abs=1e-3)
        torch.testing.assert_close(rot[0] @ centroid + trans[0], centroid, rtol=0, atol=1e-5)
        torch.testing.assert_close(
            turned_copy[:, 3:], src0[0, :, 3:].double() @ rot[0].T, rtol=0, atol=1e-5
        )
    # The network's estimate for each copy, the turn undone, is the first estimate (m).
    assert estimates.shape == (4, 4, 4)
    for estimate in estimates:
        np.testing.assert_allclose(estimate, first.T_coarse, atol=1e-4)


def test_a_turned_copy_recovers_a_pose_the_first_pass_missed():
    # A chair turned 40 deg about y: the stand-in network (ICP from identity in the normalised
    # frame) ends 80 deg off on the pair as it is, but a copy turned 30 deg sets it in the
    # right basin; that estimate, refined, explains far more of the pair.
    source, target, T_gt = partial_noisy_pair('chair', 0)
    turn = transform((0.0, 40.0, 0.0), (0.0, 0.0, 0.0))
    source = np.c_[source[:, :3] @ turn[:3, :3].T, source[:, 3:] @ turn[:3, :3].T]
    T_gt = T_gt @ np.linalg.inv(turn)
    alone = Registrar(NO_STARTS, model=IcpNetwork()).register(source, target)
    found = Registrar(NETWORK_TURNS_ONLY, model=IcpNetwork()).register(source, target)
    assert errors(alone.T_target_source, T_gt)[0] > 45.0 and not alone.valid
    assert found.candidate == 'network_turn' and found.restarted and found.valid
    assert errors(found.T_target_source, T_gt)[0] < 1.0
    assert found.fitness > alone.fitness + 0.1 and found.timings_s['network_turns'] > 0.0
    np.testing.assert_allclose(found.T_coarse, alone.T_coarse, atol=1e-12)
    # With a margin no gain can reach, the turned copies change nothing.
    refused = Registrar(
        replace_dotted(NETWORK_TURNS_ONLY, {'network_turns.margin': 1.0}), model=IcpNetwork()
    ).register(source, target)
    assert refused.candidate == 'first' and not refused.restarted
    np.testing.assert_array_equal(refused.T_target_source, alone.T_target_source)


# ------------------------------------------------------------------------------------------
# The feature candidate (FPFH matches + FGR), independent of the network's estimate

NO_TURNS = config_from_dotted(
    {'refine.all_starts': False, 'starts.turn_candidates': 0, 'network_turns.count': 0}
)
"""Near starts and the feature candidate; no far turns, no network on turned copies."""


@pytest.fixture(scope='module')
def far_off_sofa():
    """A sofa pair, prepared, and a network 60 deg off: beyond the near starts' reach."""
    source, target, T_gt = partial_noisy_pair('sofa', 2)
    probe = Registrar(RegistrarConfig(), model=FixedNetwork(np.eye(4)))
    src, tgt = probe.prepare(source), probe.prepare(target)
    network = network_at(probe, src, tgt, T_gt @ transform((60 / np.sqrt(3),) * 3, (0, 0, 0)))
    return src, tgt, T_gt, network


def test_the_feature_candidate_recovers_a_pose_no_start_reaches(far_off_sofa):
    src, tgt, T_gt, network = far_off_sofa
    starts = Registrar(
        replace_dotted(NO_TURNS, {'features.enabled': False}), model=network
    ).register(src, tgt)
    found = Registrar(NO_TURNS, model=network).register(src, tgt)
    assert errors(starts.T_coarse, T_gt)[0] == pytest.approx(60.0, abs=1e-3)
    assert errors(starts.T_target_source, T_gt)[0] > 20.0 and not starts.valid
    assert found.candidate == 'features' and found.restarted and found.valid
    rotation, translation = errors(found.T_target_source, T_gt)
    assert rotation < 1.0 and translation < 0.02
    assert found.fitness > starts.fitness + 0.1
    assert found.timings_s['features'] > 0.0


def test_the_feature_candidate_must_win_by_its_margin_within_its_reach(far_off_sofa):
    src, tgt, _, network = far_off_sofa
    for refused in (
        replace_dotted(NO_TURNS, {'starts.margin': 1.0, 'starts.turn_margin': 1.0}),
        replace_dotted(NO_TURNS, {'features.reach_deg': 45.0}),
    ):
        kept = Registrar(refused, model=network).register(src, tgt)
        assert kept.candidate != 'features'
        # A refused candidate leaves the estimate as if it had never been computed.
        alone = Registrar(
            replace_dotted(refused, {'features.enabled': False}), model=network
        ).register(src, tgt)
        np.testing.assert_array_equal(kept.T_target_source, alone.T_target_source)


def test_features_are_computed_once_per_prepared_cloud(far_off_sofa):
    src, tgt, _, network = far_off_sofa
    src, tgt = dataclasses.replace(src), dataclasses.replace(tgt)  # fresh caches
    registrar = Registrar(NO_TURNS, model=network)
    first = registrar.register(src, tgt)
    cached = {name: dict(cloud.cache) for name, cloud in (('src', src), ('tgt', tgt))}
    again = registrar.register(src, tgt)
    radii = len(RegistrarConfig().features.radii_voxels)
    assert stage(first, 'features').ran and stage(again, 'features').ran
    for name, cloud in (('src', src), ('tgt', tgt)):
        # One descriptor set per radius, the same objects the second time (not recomputed).
        assert len(cached[name]) == radii and cached[name].keys() == cloud.cache.keys()
        for key, value in cloud.cache.items():
            assert all(a is b for a, b in zip(value, cached[name][key]))
            assert value[0].shape[0] == cloud.num_dense
    np.testing.assert_array_equal(first.T_target_source, again.T_target_source)


@pytest.mark.parametrize('name', ['features', 'network_turns'])
def test_no_last_candidates_when_the_first_refinement_fits(scan_pair, name):
    source, target, _ = scan_pair
    fits = Registrar(RegistrarConfig(), model=IcpNetwork()).register(source, target)
    assert fits.valid and fits.candidate == 'first' and name not in fits.timings_s
    skipped = stage(fits, name)
    assert (
        not skipped.ran and skipped.candidates == () and 'fallback_below_fitness' in skipped.note
    )


def test_a_confident_first_refinement_skips_the_candidate_stages(scan_pair):
    source, target, T_gt = scan_pair
    # Every fit counts as poor, so that the quality alone decides whether the stages run.
    poor = {'refine.fallback_below_fitness': 1.0}
    sure, unsure = constant_quality(20.0), constant_quality(-20.0)
    skipped = Registrar(config_from_dotted(poor), model=IcpNetwork(), quality=sure).register(
        source, target
    )
    assert skipped.quality > 0.99 and 'network_turns' not in skipped.timings_s
    for name in ('starts', 'features', 'network_turns'):
        note = stage(skipped, name).note
        assert not stage(skipped, name).ran and 'refine.fallback_below_quality 0.95' in note
    assert errors(skipped.T_target_source, T_gt)[0] < 0.5
    ran = Registrar(config_from_dotted(poor), model=IcpNetwork(), quality=unsure).register(
        source, target
    )
    assert ran.quality < 0.01 and stage(ran, 'network_turns').ran
    # 1 turns the quality's say off: the stages run however sure it is.
    always = config_from_dotted({**poor, 'refine.fallback_below_quality': 1.0})
    forced = Registrar(always, model=IcpNetwork(), quality=sure).register(source, target)
    assert forced.quality > 0.99 and stage(forced, 'network_turns').ran


def test_features_of_a_large_frame_use_a_bounded_subset(scan_pair):
    source, _, _ = scan_pair
    registrar = Registrar(
        config_from_dotted({'features.max_points': 500}), model=FixedNetwork(np.eye(4))
    )
    prepared = registrar.prepare(source)
    assert prepared.num_dense > 500
    radius = 6 * prepared.voxel_size_m
    points, features, valid = cloud_features(prepared, radius, registrar.config)
    assert points.shape == (500, 3) and features.shape == (500, 33) and valid.mean() > 0.9
    dense = {tuple(p) for p in prepared.points}
    assert all(tuple(p) in dense for p in points)
    again = cloud_features(prepared, radius, registrar.config)
    assert all(a is b for a, b in zip(again, (points, features, valid)))


# ------------------------------------------------------------------------------------------
# The trace


STAGES = (
    'prepare',
    'network',
    'start',
    'refine',
    'starts',
    'features',
    'network_turns',
    'validation',
)


def test_the_trace_records_every_stage_and_the_winner(far_off_sofa):
    src, tgt, _, network = far_off_sofa
    registration = Registrar(NO_TURNS, model=network).register(src, tgt)
    assert tuple(s.name for s in registration.trace) == STAGES
    assert all(s.seconds >= 0.0 for s in registration.trace)
    for name in ('prepare', 'network', 'refine'):
        assert stage(registration, name).seconds <= registration.timings_s[name] + 1e-9
    assert stage(registration, 'start').note.startswith('network')
    winners = [(s.name, c.kind) for s in registration.trace for c in s.candidates if c.won]
    assert registration.candidate == 'features' and winners[-1] == ('features', 'features')
    (features,) = stage(registration, 'features').candidates
    assert features.won and features.fitness == pytest.approx(registration.fitness)
    assert features.score <= features.explained <= 1.0
    # Stages turned off say so; the network turns are off in NO_TURNS.
    assert not stage(registration, 'network_turns').ran
    assert 'count is 0' in stage(registration, 'network_turns').note
    text = format_trace(registration)
    lines = len(STAGES) + sum(len(s.candidates) for s in registration.trace) + 1
    assert len(text.splitlines()) == lines
    assert stage(registration, 'refine').candidates[0].note in text  # the first refinement
    assert 'skipped: network_turns.count is 0' in text and "candidate 'features'" in text


def test_the_trace_of_an_unusable_network_estimate(scan_pair):
    source, target, _ = scan_pair
    broken = Registrar(ONE_START, model=FixedNetwork(np.full((4, 4), np.nan)))
    registration = broken.register(source, target)
    assert [s.name for s in registration.trace] == ['prepare', 'network']
    assert 'non-rigid' in stage(registration, 'network').note
    assert format_trace(registration).splitlines()[-1].endswith(registration.reason)
