"""One typed configuration for ROPNet; every default is the paper's value.

Sections mirror the paper: the context-guided module (Sec. 3.2, App. A), the TFMR module
(Sec. 3.3, App. A-B), the losses (Sec. 3.4, App. A), the pair protocol (Sec. 4.3, RPMNet's) and
training (App. B). Where the paper is silent the value follows RPMNet, which ROPNet builds on, and
the field's docstring says so.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, TypeVar

from ropnet_core.errors import InputError

__all__ = [
    'MODEL_FRAMES',
    'CGConfig',
    'LossConfig',
    'ModelConfig',
    'PairConfig',
    'TFMRConfig',
    'TrainConfig',
    'config_from_dict',
    'config_to_dict',
]


MODEL_FRAMES = ('input', 'canonical', 'invariant')
"""Values of ``ModelConfig.frame``."""


@dataclass(frozen=True)
class CGConfig:
    """Context-guided module: PointNet encoder and the two decoders (App. A)."""

    in_channels: int = 3
    """Encoder input channels: 3 (xyz)."""
    encoder_channels: tuple[int, ...] = (64, 64, 64, 128, 512)
    transform_decoder_channels: tuple[int, ...] = (512, 512, 256, 7)
    overlap_decoder_channels: tuple[int, ...] = (512, 512, 256, 2)
    factorized_overlap_decoder: bool = True
    """Split the overlap decoder's first layer into a per-point and a per-cloud part (exact)."""


@dataclass(frozen=True)
class TFMRConfig:
    """Transformer-based feature matching removal (Sec. 3.3, App. A-B)."""

    num_neighbors: int = 64
    """k of the PPF neighbourhood (RPMNet's value; the paper does not state it)."""
    radius: float = 0.3
    """Ball-query radius of the PPF neighbourhood (RPMNet's value)."""
    neighbour_dilation: int = 1
    """Take every d-th of the ``d * num_neighbors`` nearest points (dilated kNN, as in DGCNN),
    those beyond ``radius`` replaced by the nearest. 1 is the plain ball query. With fewer
    neighbours than the paper's, a dilation keeps the neighbourhood's reach: at 717 points the
    16th nearest lies about 0.15 away, the 64th about 0.28 (the radius)."""
    local_channels: tuple[int, ...] = (64, 128, 192)
    """Shared MLP mu_theta over [m_i, m_i - x, PPF_i]; the last is C_p."""
    attention_channels: int = 192
    """Output channels of each offset-attention block (192 in the paper)."""
    num_attention_blocks: int = 4
    qk_reduction: int = 4
    """C_0 = attention_channels / qk_reduction (PCT's choice)."""
    group_norm_groups: int = 8
    top_n1: int = 448
    """Source points kept by overlap score."""
    top_prob_train: float = 0.6
    top_prob_test: float = 0.4
    top_k_train: int = 3
    top_k_test: int = 1
    iters_train: int = 1
    iters_test: int = 2
    neighbour_search: str = 'auto'
    """How the kNN candidates are found (:func:`ropnet_core.geometry.knn`): ``auto``, ``kdtree`` or
    ``matmul``. Implementation only: the neighbour lists are the same up to the order of ties."""


@dataclass(frozen=True)
class ModelConfig:
    """The whole network."""

    cg: CGConfig = field(default_factory=CGConfig)
    tfmr: TFMRConfig = field(default_factory=TFMRConfig)
    frame: str = 'input'
    """Frame the network runs in (not in the paper): ``'input'`` (the pair as given, as in the
    paper, whose targets are always upright) or ``'canonical'`` (the target's centroid and
    principal axes, :func:`ropnet_core.frames.canonical_frame`; the estimate is mapped back),
    which makes the estimate independent of the world frame the pair comes in; or
    ``'invariant'``: rotation-invariant features, where the CG module and the transformer see
    only the point pair features of each point's neighbours, coordinates enter only the weighted
    SVD, and T0 is the centroid offset (no transformation decoder), so the estimate is
    equivariant by construction in any frame."""

    def __post_init__(self) -> None:
        if self.frame not in MODEL_FRAMES:
            raise InputError(f'model.frame must be one of {MODEL_FRAMES}, got {self.frame!r}')


@dataclass(frozen=True)
class LossConfig:
    """Loss weights (App. A) and the overlap label threshold (App. B)."""

    weight_fin: float = 1.0
    weight_ol: float = 0.1
    weight_init: float = 1.0
    overlap_threshold: float = 0.05
    weight_similarity: float = 0.0
    """Dense similarity supervision (not in the paper; 0 keeps the paper's loss)."""
    similarity_temperature: float = 0.1
    overlap_pos_weight: float = 1.0
    """Weight of the positive class in L_ol (1 = the paper's plain cross-entropy)."""


@dataclass(frozen=True)
class PairConfig:
    """Pair generation protocol (Sec. 4.3, following RPMNet)."""

    num_points: int = 1024
    """Points sampled independently for source and target ("twice sample")."""
    keep_ratio: float = 0.7
    """Fraction kept by the random-plane crop: 717 of 1024."""
    rot_max_deg: float = 45.0
    trans_max: float = 0.5
    noise_sigma: float = 0.01
    noise_clip: float = 0.05
    """RPMNet's clip of the Gaussian noise (5 sigma)."""
    noise: bool = True
    flip: bool = True
    """Horizontal flip augmentation (training only)."""
    random_frame: bool = False
    """Put every pair in its own random world frame (not in the paper): a Haar-uniform rotation
    and an offset of U[-random_frame_offset, random_frame_offset] per axis applied to both
    clouds, ``T_gt`` conjugated (:func:`ropnet_core.frames.pair_in_frame`). The random-frame
    protocol for test pairs, SO(3) augmentation for training pairs."""
    random_frame_offset: float = 1.0
    overlap_threshold: float = 0.05
    partiality: str = 'crop'
    """How each cloud is made partial: ``'crop'``, the paper's random-plane crop; ``'view'``,
    the points a camera sees (hidden-point removal), source and target from two viewpoints;
    ``'mixed'``, ``'view'`` for a fraction ``view_fraction`` of the pairs, ``'crop'`` for the
    rest. Both keep ``ceil(keep_ratio * num_points)`` points per cloud."""
    view_fraction: float = 0.5
    """Share of view pairs when ``partiality`` is ``'mixed'``."""
    view_distance_min: float = 2.0
    """Closest camera, as a multiple of the shape's radius about its centroid."""
    view_distance_max: float = 3.0
    """Farthest camera, in shape radii."""
    view_angle_min_deg: float = 20.0
    """Smallest angle between the two cameras seen from the shape's centroid (degrees)."""
    view_angle_max_deg: float = 60.0
    """Largest angle between the two cameras (degrees)."""
    view_hpr_radius: float = 100.0
    """Radius of the hidden-point removal's spherical flip, as a multiple of the farthest
    point's distance from the camera (Katz et al. 2007): larger marks more points visible."""
    view_backface_culling: bool = True
    """Also drop the points whose normal faces away from the camera (hidden-point removal keeps
    some near the silhouette); needs outward normals."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (App. B)."""

    lr: float = 1e-4
    batch_size: int = 8
    epochs: int = 600
    restart_first: int = 40
    """Cosine annealing with warm restarts: first restart after this many epochs."""
    restart_mult: int = 2
    weight_decay: float = 0.0
    warmup_steps: int = 0
    seed: int = 0
    bf16: bool = False
    grad_clip: float = 0.0
    rotation_curriculum_steps: int = 0
    """Rotation curriculum (not in the paper; 0 = off): for this many optimiser steps every
    training pair's rotation angle is scaled by a factor growing linearly from
    ``rotation_curriculum_start`` to 1 (same axis, same target, same overlap labels)."""
    rotation_curriculum_start: float = 0.25
    early_num_points: int = 0
    """Fewer points early (not in the paper; 0 = off): for the first ``early_steps`` optimiser
    steps the training pairs sample this many points per cloud instead of
    ``pairs.num_points`` (before the crop), which makes those steps about twice as fast."""
    early_steps: int = 0
    cg_first_steps: int = 0
    """Train the CG module alone (L_init + L_ol, TFMR skipped) for this many optimiser steps
    first (not in the paper; 0 = off)."""
    final_decay_fraction: float = 0.0
    """Warm-up, stable, decay (not in the paper; 0 = off): over the last this fraction of the
    run the learning rate falls linearly from the schedule's value to zero. The run's length is
    this invocation's ``--time-budget-min`` when one is given (rank 0's clock, so a resumed run
    decays again at the end of its own budget), else ``--max-steps``, else ``epochs``."""
    ema_decay: float = 0.0
    """Exponential moving average of the weights (not in the paper; 0 = off): after every
    optimiser step ``ema = d * ema + (1 - d) * weights`` with ``d = min(ema_decay,
    (1 + n) / (10 + n))`` after ``n`` updates. The average is validated beside the weights
    (``ema_*`` columns of ``val_log.csv``) and written as ``last_ema.pt``; it never feeds back
    into training."""


_T = TypeVar('_T')


def config_to_dict(config: Any) -> dict[str, Any]:
    """Nested plain dict of a config dataclass (tuples become lists)."""

    def convert(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: convert(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [convert(v) for v in value]
        return value

    return convert(config)


def config_from_dict(cls: type[_T], data: dict[str, Any] | None) -> _T:
    """Build ``cls`` from a (partial) nested dict; unknown keys raise :class:`InputError`.

    Args:
        cls: a config dataclass type.
        data: nested mapping, e.g. from YAML; missing keys keep their defaults.
    """
    data = dict(data or {})
    kwargs: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(f'{cls.__name__}: unknown keys {unknown}; valid: {sorted(fields)}')
    for name, value in data.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            if not isinstance(value, dict):
                raise InputError(f'{cls.__name__}.{name} must be a mapping, got {value!r}')
            kwargs[name] = config_from_dict(type(default), value)
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise InputError(f'{cls.__name__}.{name} must be a bool, got {value!r}')
            kwargs[name] = value
        elif isinstance(default, (int, float)) and not isinstance(value, (int, float)):
            raise InputError(f'{cls.__name__}.{name} must be a number, got {value!r}')
        else:
            kwargs[name] = type(default)(value) if isinstance(default, (int, float)) else value
    return cls(**kwargs)
