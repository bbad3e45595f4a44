"""Checkpoints that are missing, damaged, foreign or malicious give a clear CheckpointError.

Every error names the file and what does not match. Loading never executes pickled code: a
payload that runs code when unpickled normally (shown by loading it unsafely here) is refused
and its side effect never happens. The same errors reach the node and the Registrar through the
``checkpoint`` parameter.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from pointcloud2_oracle import fuzz_settings
from synthetic_scenes import SMALL_MODEL as SMALL

from ropnet_core.checkpoint import (
    load_checkpoint,
    load_model,
    save_checkpoint,
    validate_checkpoint_path,
)
from ropnet_core.config import CGConfig, ModelConfig, config_to_dict
from ropnet_core.errors import CheckpointError
from ropnet_core.model import ROPNet
from ropnet_core.registration import NetworkConfig, Registrar, RegistrarConfig
from ropnet_ros import register_node

OTHER = ModelConfig(
    cg=CGConfig(
        encoder_channels=(16, 48),
        transform_decoder_channels=(32, 7),
        overlap_decoder_channels=(32, 2),
    ),
    tfmr=SMALL.tfmr,
)


@pytest.fixture(scope='module')
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(3)
    return save_checkpoint(tmp_path_factory.mktemp('good') / 'small.pt', ROPNet(SMALL))


def _payload(path: Path) -> dict:
    return torch.load(path, weights_only=True)


def _rewrite(good: Path, target: Path, **changes: object) -> Path:
    payload = _payload(good)
    payload.update(changes)
    torch.save(payload, target)
    return target


# Paths ---------------------------------------------------------------------------------------


def test_paths_are_validated_before_anything_is_read(tmp_path: Path, good: Path) -> None:
    with pytest.raises(CheckpointError, match=r'checkpoint .*missing\.pt does not exist'):
        load_model(tmp_path / 'missing.pt')
    with pytest.raises(CheckpointError, match=r'is a directory, not a checkpoint file'):
        load_model(tmp_path)
    renamed = tmp_path / 'weights.yaml'
    renamed.write_bytes(good.read_bytes())
    with pytest.raises(
        CheckpointError,
        match=r"weights\.yaml has the suffix '\.yaml'.*\.pt or "
        r'\.pth',
    ):
        load_checkpoint(renamed)
    empty = tmp_path / 'empty.pt'
    empty.touch()
    with pytest.raises(CheckpointError, match=r'empty\.pt is empty \(0 bytes\)'):
        load_model(empty)
    fifo = tmp_path / 'pipe.pt'
    os.mkfifo(fifo)
    with pytest.raises(CheckpointError, match='pipe.pt is not a regular file'):
        load_model(fifo)  # must not block reading a pipe
    link = tmp_path / 'link.pth'
    link.symlink_to(good)
    assert validate_checkpoint_path(link) == link
    load_model(link)


# Damaged files ---------------------------------------------------------------------------------


@fuzz_settings(40)
@given(fraction=st.floats(0.0, 0.999))
def test_every_truncation_is_a_clear_error(
    tmp_path_factory: pytest.TempPathFactory, good: Path, fraction: float
) -> None:
    data = good.read_bytes()
    truncated = tmp_path_factory.mktemp('cut') / 'cut.pt'
    truncated.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(CheckpointError, match=r'cut\.pt (is empty|cannot be read)'):
        load_model(truncated)


@fuzz_settings(40)
@given(position=st.floats(0.0, 0.999), value=st.integers(0, 255))
def test_corrupted_bytes_never_escape_as_another_error(
    tmp_path_factory: pytest.TempPathFactory, good: Path, position: float, value: int
) -> None:
    data = bytearray(good.read_bytes())
    data[int(len(data) * position)] = value
    corrupted = tmp_path_factory.mktemp('flip') / 'flip.pt'
    corrupted.write_bytes(bytes(data))
    try:
        model = load_model(corrupted)
    except CheckpointError as err:
        assert 'flip.pt' in str(err)
    else:
        # A flip inside tensor data can go unnoticed, but never yields a NaN/Inf weight.
        assert all(
            torch.isfinite(t).all() for t in model.state_dict().values() if t.is_floating_point()
        )


def test_non_finite_weights_are_refused(tmp_path: Path, good: Path) -> None:
    payload = _payload(good)
    name = min(payload['state_dict'])
    payload['state_dict'][name] = torch.full_like(payload['state_dict'][name], float('nan'))
    torch.save(payload, tmp_path / 'nan.pt')
    with pytest.raises(CheckpointError, match=rf'nan\.pt holds non-finite .*{name}'):
        load_model(tmp_path / 'nan.pt')


# Foreign files ---------------------------------------------------------------------------------


def test_foreign_and_malformed_payloads_name_what_is_wrong(tmp_path: Path, good: Path) -> None:
    cases = {
        'not a ROPNet checkpoint': {'format': 'something-else'},
        'has checkpoint version 7, this package reads version 1': {'version': 7},
        'model_config must be a mapping, got list': {'model_config': [1, 2]},
        r"model config does not match this package: .*unknown keys \['wings'\]": {
            'model_config': {'wings': 2}
        },
        'model config does not match this package': {
            'model_config': {'cg': {'encoder_channels': 5}}
        },
        'holds no state_dict': {'state_dict': [torch.zeros(1)]},
        r"state_dict entries that are not named tensors: \['cg.encoder.0.weight'\]": {
            'state_dict': {**_payload(good)['state_dict'], 'cg.encoder.0.weight': 3.0}
        },
        'extra must be a mapping, got str': {'extra': 'notes'},
    }
    for index, (match, changes) in enumerate(cases.items()):
        path = _rewrite(good, tmp_path / f'case{index}.pt', **changes)
        with pytest.raises(CheckpointError, match=rf'case{index}\.pt.*{match}|{match}'):
            load_model(path)
    torch.save(torch.zeros(3), tmp_path / 'tensor.pt')
    with pytest.raises(CheckpointError, match=r'tensor\.pt is not a ROPNet checkpoint'):
        load_model(tmp_path / 'tensor.pt')
    (tmp_path / 'text.pt').write_text('model: small\n')
    with pytest.raises(CheckpointError, match=r'text\.pt cannot be read .*not a torch file'):
        load_model(tmp_path / 'text.pt')


def test_another_architecture_names_the_mismatching_weights(tmp_path: Path, good: Path) -> None:
    # Weights of OTHER under SMALL's config: the shapes of one encoder layer differ.
    other = save_checkpoint(tmp_path / 'other.pt', ROPNet(OTHER))
    mixed = _rewrite(good, tmp_path / 'mixed.pt', state_dict=_payload(other)['state_dict'])
    with pytest.raises(
        CheckpointError,
        match=r'mixed\.pt does not match the ROPNet architecture: .*shape '
        r'mismatches \[.*cg\.encoder.*\(48, 16.*\) vs \(32, 16',
    ):
        load_model(mixed)
    partial = _payload(good)
    removed = max(partial['state_dict'])
    del partial['state_dict'][removed]
    torch.save(partial, tmp_path / 'partial.pt')
    with pytest.raises(CheckpointError, match=rf"partial\.pt .*missing \['{removed}'\]"):
        load_model(tmp_path / 'partial.pt')


def test_another_config_names_the_differing_fields(tmp_path: Path, good: Path) -> None:
    with pytest.raises(
        CheckpointError,
        match=r'small\.pt was trained with a different model config: '
        r'cg\.encoder_channels: \[16, 32\] in the file, \[16, 48\] '
        r'expected$',
    ):
        load_model(good, config=OTHER)
    unbuildable = config_to_dict(SMALL)
    unbuildable['tfmr']['group_norm_groups'] = 5  # does not divide the channels
    path = _rewrite(good, tmp_path / 'groups.pt', model_config=unbuildable)
    with pytest.raises(
        CheckpointError,
        match=r'groups\.pt: its model config cannot build a '
        r'ROPNet',
    ):
        load_model(path)


# Pickled code ----------------------------------------------------------------------------------


class Payload:
    """Unpickling it normally creates ``marker``: the stand-in for arbitrary code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (open, (str(self.marker), 'w'))


def test_pickled_code_is_never_executed(tmp_path: Path, good: Path) -> None:
    marker = tmp_path / 'executed'
    path = _rewrite(good, tmp_path / 'evil.pt', extra={'hook': Payload(marker)})
    with pytest.raises(
        CheckpointError,
        match=r'evil\.pt cannot be read: it holds pickled '
        r'objects .*weights_only=True',
    ):
        load_model(path)
    with pytest.raises(CheckpointError, match='weights_only=True'):
        load_checkpoint(path)
    assert not marker.exists()
    # The payload is live: an unsafe load would have run it.
    torch.load(path, weights_only=False)
    assert marker.exists()


# Through the parameters -------------------------------------------------------------------------


def test_registrar_and_node_report_a_bad_checkpoint_parameter(
    tmp_path: Path, good: Path, caplog
) -> None:
    with pytest.raises(CheckpointError, match=r'nope\.pt does not exist'):
        Registrar(RegistrarConfig(network=NetworkConfig(checkpoint=str(tmp_path / 'nope.pt'))))
    with pytest.raises(CheckpointError, match='is a directory'):
        Registrar(RegistrarConfig(network=NetworkConfig(checkpoint=str(tmp_path))))
    assert (
        Registrar(RegistrarConfig(network=NetworkConfig(checkpoint=str(good)))).model.config
        == SMALL
    )
    code = register_node.main(
        [
            'register_node',
            '--ros-args',
            '-p',
            f'checkpoint:={tmp_path / "nope.pt"}',
            '-p',
            'checkpoint_retry_s:=0.0',
        ]
    )
    assert code == 1


# Security pass over every file-reading entry point -----------------------------------------------

UNSAFE_LOADS = {
    'torch.load(': 'weights_only=True',
    'np.load(': 'allow_pickle=False',
    'numpy.load(': 'allow_pickle=False',
}
FORBIDDEN = re.compile(
    r'\bpickle\.loads?\(|\byaml\.(load|unsafe_load|full_load)\(|'
    r'\bmarshal\.loads?\(|\bshelve\.open\(|\bdill\.|\bjoblib\.load\(|'
    r'(?<![\w.])(eval|exec)\('
)


def unsafe_reads(source: str) -> list[str]:
    """Lines of ``source`` that read data with a loader able to run code."""
    problems = []
    for number, line in enumerate(source.splitlines(), 1):
        code = line.split('#', 1)[0]
        problems += [
            f'{number}: {call} without {required}'
            for call, required in UNSAFE_LOADS.items()
            if call in code and required not in code
        ]
        if FORBIDDEN.search(code):
            problems.append(f'{number}: {code.strip()}')
    return problems


def test_the_unsafe_read_scan_finds_what_it_looks_for() -> None:
    assert unsafe_reads(
        'x = torch.load(path)\ny = np.load(f)\nz = pickle.loads(b)\n'
        'yaml.load(t)\neval(s)\nmodel.eval()\nyaml.safe_load(t)\n'
    ) == [
        '1: torch.load( without weights_only=True',
        '2: np.load( without allow_pickle=False',
        '3: z = pickle.loads(b)',
        '4: yaml.load(t)',
        '5: eval(s)',
    ]


def test_no_file_is_read_with_an_unsafe_loader(repo_root: Path) -> None:
    # Every reader of the package and its tools: torch only with weights_only=True, numpy only
    # with allow_pickle=False, YAML only through safe_load; no pickle, marshal, eval.
    sources = [
        p
        for folder in ('ropnet_core', 'ropnet_ros', 'benchmarks')
        for p in sorted((repo_root / folder).rglob('*.py'))
    ]
    assert len(sources) > 20
    problems = [
        f'{path.relative_to(repo_root)}:{problem}'
        for path in sources
        for problem in unsafe_reads(path.read_text(encoding='utf-8'))
    ]
    assert problems == []


def test_pairs_files_refuse_pickled_arrays(tmp_path: Path) -> None:
    from ropnet_core.data.pairs import load_pairs
    from ropnet_core.errors import DatasetError

    marker = tmp_path / 'executed'
    payload = np.empty(1, dtype=object)
    payload[0] = Payload(marker)
    np.savez(tmp_path / 'pairs.npz', src=payload)
    with pytest.raises(
        DatasetError,
        match=r'pairs\.npz: not a readable NPZ file: Object arrays '
        r'cannot be loaded',
    ):
        load_pairs(tmp_path / 'pairs.npz')
    assert not marker.exists()
