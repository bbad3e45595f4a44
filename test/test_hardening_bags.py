"""Damaged bags and a full output disk through ``ropnet-replay``: a clear error, exit code 1,
and whatever was written before the fault stays readable.

Bags are small runs of the simulator (``ropnet_ros.simulate.write_simulation``, the library
behind ``ropnet-simulate``, with a 32 x 24 depth camera) in sqlite3 and mcap, then truncated,
corrupted, mislabelled or replayed onto an output whose writes start failing with ENOSPC part
way. The registrar is a still stand-in (identity, always valid): the faults are in the files.
"""

from __future__ import annotations

import errno
import json
import shutil
import sqlite3
import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, Writer
from rosbags.typesys import Stores, get_typestore

import ropnet_ros.replay as replay_module
from ropnet_ros.scenes import DepthCamera, turntable_scenario
from ropnet_ros.simulate import write_simulation
from ropnet_ros.trajectory import read_tum

NUM_FRAMES = 6
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


class StillRegistrar:
    """Identity, always valid: every readable frame is registered."""

    def prepare(self, cloud: np.ndarray) -> np.ndarray:
        return np.asarray(cloud)

    def register(self, source: np.ndarray, target: np.ndarray, initial: Any = None) -> Any:
        return SimpleNamespace(
            T_target_source=np.eye(4),
            valid=True,
            reason='',
            fitness=1.0,
            inlier_rmse=0.0,
            overlap_score=np.full(len(source), 0.5),
            representative_idx=np.arange(min(3, len(source))),
            timings_s={},
        )


@pytest.fixture(scope='module')
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """storage -> a simulated run folder (bag/, ground_truth.tum)."""
    root = tmp_path_factory.mktemp('sim')
    scenario = turntable_scenario(1, DepthCamera(width=32, height=24))
    return {
        storage: write_simulation(
            root / storage, num_frames=NUM_FRAMES, seed=1, storage=storage, scenario=scenario
        ).bag_path.parent
        for storage in ('sqlite3', 'mcap')
    }


@pytest.fixture
def cli(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> Callable[..., tuple[int, str]]:
    """Run ``ropnet-replay`` with the still registrar: (exit code, stderr)."""
    monkeypatch.setattr(replay_module, 'default_registrar', lambda settings: StillRegistrar())

    def run(bag: Path, out: Path, *args: str) -> tuple[int, str]:
        capsys.readouterr()
        code = replay_module.main([str(bag), '--output', str(out), '--no-progress', *args])
        return code, capsys.readouterr().err

    return run


def copy_bag(run: Path, tmp_path: Path) -> Path:
    bag = tmp_path / 'input' / 'bag'
    shutil.copytree(run / 'bag', bag)
    return bag


def data_file(bag: Path) -> Path:
    return next(p for p in bag.iterdir() if p.suffix in ('.db3', '.mcap'))


def readable_outputs(out: Path) -> dict[str, int]:
    """Read back everything in ``out``: message counts per topic and the TUM poses."""
    found: dict[str, int] = {}
    if (out / 'bag').exists():
        with Reader(out / 'bag') as reader:
            for connection, _, data in reader.messages():
                TYPESTORE.deserialize_cdr(data, connection.msgtype)
                found[connection.topic] = found.get(connection.topic, 0) + 1
    if (out / 'trajectory.tum').exists():
        found['tum'] = len(read_tum(out / 'trajectory.tum'))
    if (out / 'summary.json').exists():
        found['summary frames'] = json.loads((out / 'summary.json').read_text())['frames']
    return found


def assert_consistent(found: dict[str, int]) -> None:
    """The odometry in the bag, the TUM file and the summary agree on the frames written."""
    odometry = found.get('/register_node/odometry', 0)
    if 'tum' in found:
        assert found['tum'] == odometry == found['summary frames']


# Truncated files -------------------------------------------------------------------------------


@pytest.mark.parametrize('fraction', [0.05, 0.3, 0.6, 0.9, 0.999])
@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_truncated_data_file(runs, tmp_path, cli, storage: str, fraction: float) -> None:
    bag = copy_bag(runs[storage], tmp_path)
    path = data_file(bag)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    code, err = cli(bag, tmp_path / 'out')
    found = readable_outputs(tmp_path / 'out')
    assert_consistent(found)
    if code == 0:
        # Only free space was cut (sqlite's last page): nothing is lost, nothing to report.
        assert found['summary frames'] == NUM_FRAMES
    else:
        assert code == 1
        assert 'ropnet-replay: error:' in err and str(bag) in err


@pytest.mark.parametrize('damage', ['truncated', 'missing', 'not yaml', 'data file missing'])
def test_damaged_metadata(runs, tmp_path, cli, damage: str) -> None:
    bag = copy_bag(runs['sqlite3'], tmp_path)
    metadata = bag / 'metadata.yaml'
    if damage == 'truncated':
        metadata.write_text(metadata.read_text()[:150])
    elif damage == 'missing':
        metadata.unlink()
    elif damage == 'not yaml':
        metadata.write_text('rosbag2_bagfile_information: [\n')
    else:
        data_file(bag).unlink()
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'cannot open the bag' in err
    assert not (tmp_path / 'out').exists()


# Corrupt sqlite3 -------------------------------------------------------------------------------


def test_corrupt_sqlite_header(runs, tmp_path, cli) -> None:
    bag = copy_bag(runs['sqlite3'], tmp_path)
    path = data_file(bag)
    data = bytearray(path.read_bytes())
    data[:16] = b'not a database!!'
    path.write_bytes(bytes(data))
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'cannot open the bag' in err and 'not a database' in err
    assert not (tmp_path / 'out').exists()


def test_corrupt_sqlite_pages_half_way(runs, tmp_path, cli) -> None:
    bag = copy_bag(runs['sqlite3'], tmp_path)
    path = data_file(bag)
    with sqlite3.connect(path) as connection:
        page_size = connection.execute('PRAGMA page_size').fetchone()[0]
        pages = connection.execute('PRAGMA page_count').fetchone()[0]
    data = bytearray(path.read_bytes())
    # Wipe the b-tree pages of the second half of the file: reading stops there.
    for page in range(pages // 2, pages):
        data[page * page_size : page * page_size + 8] = b'\xff' * 8
    path.write_bytes(bytes(data))
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'ropnet-replay: error:' in err
    assert 'malformed' in err or 'damaged' in err or 'cannot open' in err
    assert_consistent(readable_outputs(tmp_path / 'out'))


def test_corrupt_message_rows_are_skipped_and_counted(runs, tmp_path, cli) -> None:
    bag = copy_bag(runs['sqlite3'], tmp_path)
    with sqlite3.connect(data_file(bag)) as connection:
        ids = [
            row[0]
            for row in connection.execute(
                'SELECT messages.id FROM messages JOIN topics ON messages.topic_id = topics.id '
                "WHERE topics.name = '/points' ORDER BY messages.id"
            )
        ]
        connection.execute('UPDATE messages SET data = ? WHERE id = ?', (b'\x00\x01', ids[2]))
        connection.execute('UPDATE messages SET data = ? WHERE id = ?', (b'', ids[3]))
    code, _ = cli(bag, tmp_path / 'out')
    assert code == 0
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert (summary['messages'], summary['malformed'], summary['frames']) == (
        NUM_FRAMES,
        2,
        NUM_FRAMES - 2,
    )


# Corrupt mcap ----------------------------------------------------------------------------------


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of the top-level records of an mcap file."""
    records, position = [], 8
    while position + 9 <= len(data):
        opcode = data[position]
        (length,) = struct.unpack_from('<Q', data, position + 1)
        records.append((opcode, position, length))
        position += 9 + length
    return records


def _chunk_records_range(data: bytes, offset: int) -> tuple[int, int]:
    """Start and end of the records inside the chunk record at ``offset``."""
    body = offset + 9
    (compression_length,) = struct.unpack_from('<I', data, body + 28)
    (records_length,) = struct.unpack_from('<Q', data, body + 32 + compression_length)
    start = body + 32 + compression_length + 8
    return start, start + records_length


def with_chunk_crcs(path: Path) -> None:
    """Write each chunk's CRC, as ``ros2 bag record`` does (rosbags writes 0: none)."""
    data = bytearray(path.read_bytes())
    for opcode, offset, _ in _records(bytes(data)):
        if opcode == 0x06:
            start, end = _chunk_records_range(bytes(data), offset)
            struct.pack_into('<I', data, offset + 9 + 24, zlib.crc32(data[start:end]))
    path.write_bytes(bytes(data))


def test_corrupt_mcap_chunk_with_crc_is_an_error(runs, tmp_path, cli) -> None:
    bag = copy_bag(runs['mcap'], tmp_path)
    path = data_file(bag)
    with_chunk_crcs(path)
    code, _ = cli(bag, tmp_path / 'clean')
    assert code == 0  # the CRCs written are right
    data = bytearray(path.read_bytes())
    chunk = next(offset for opcode, offset, _ in _records(bytes(data)) if opcode == 0x06)
    start, end = _chunk_records_range(bytes(data), chunk)
    data[(start + end) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'damaged' in err and 'checksum mismatch' in err
    assert_consistent(readable_outputs(tmp_path / 'out'))


@pytest.mark.parametrize('where', ['opcode', 'length', 'channel'])
def test_corrupt_mcap_records_without_crc_are_an_error(runs, tmp_path, cli, where: str) -> None:
    # rosbags writes no CRCs: damage to a message record goes unnoticed by the reader, which
    # skips it. The replay compares what it read with the message count the bag declares.
    bag = copy_bag(runs['mcap'], tmp_path)
    path = data_file(bag)
    data = bytearray(path.read_bytes())
    chunk = next(offset for opcode, offset, _ in _records(bytes(data)) if opcode == 0x06)
    start, end = _chunk_records_range(bytes(data), chunk)
    points_records, position = [], start
    while position < end:
        # Message records (0x05) start with their channel id; channel 1 is /points.
        if data[position] == 0x05 and struct.unpack_from('<H', data, position + 9)[0] == 1:
            points_records.append(position)
        position += 9 + struct.unpack_from('<Q', data, position + 1)[0]
    last = points_records[-1]
    if where == 'opcode':
        data[last] = 0x7F
    elif where == 'length':
        struct.pack_into('<Q', data, last + 1, 2**33)
    else:
        struct.pack_into('<H', data, last + 9, 99)
    path.write_bytes(bytes(data))
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'ropnet-replay: error:' in err and str(bag) in err
    assert 'damaged' in err
    found = readable_outputs(tmp_path / 'out')
    assert_consistent(found)


# Wrong types -----------------------------------------------------------------------------------


def _bag_with(path: Path, topics: dict[str, tuple[str, list[bytes]]]) -> Path:
    with Writer(path, version=9) as writer:
        for topic, (msgtype, payloads) in topics.items():
            connection = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            for index, payload in enumerate(payloads):
                writer.write(connection, 10**9 + index * 10**8, payload)
    return path


def _strings(count: int) -> list[bytes]:
    message = TYPESTORE.types['std_msgs/msg/String'](data='not a cloud')
    return [TYPESTORE.serialize_cdr(message, 'std_msgs/msg/String')] * count


def test_topic_of_the_wrong_type(runs, tmp_path, cli) -> None:
    bag = _bag_with(tmp_path / 'strings', {'/points': ('std_msgs/msg/String', _strings(3))})
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'has no sensor_msgs/msg/PointCloud2 topic' in err
    assert '/points (std_msgs/msg/String)' in err
    code, err = cli(runs['sqlite3'] / 'bag', tmp_path / 'out', '--topic', '/ground_truth')
    assert code == 1 and "'/ground_truth' is not a sensor_msgs/msg/PointCloud2 topic" in err
    assert not (tmp_path / 'out').exists()


def test_mislabelled_topic_whose_messages_are_not_clouds(tmp_path, cli) -> None:
    # Declared PointCloud2, holding String messages: every message is unreadable.
    bag = _bag_with(
        tmp_path / 'mislabelled', {'/points': ('sensor_msgs/msg/PointCloud2', _strings(4))}
    )
    code, err = cli(bag, tmp_path / 'out')
    assert code == 1 and 'none of the 4 messages' in err and '/points' in err
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert summary['malformed'] == 4 and summary['frames'] == 0


# A full output disk ----------------------------------------------------------------------------


def _failing_after(count: int) -> Callable[..., None]:
    """A ``Writer.write`` that raises ENOSPC from the ``count``-th call on."""
    original = Writer.write
    calls = {'n': 0}

    def write(self: Writer, *args: Any, **kwargs: Any) -> None:
        calls['n'] += 1
        if calls['n'] > count:
            raise OSError(errno.ENOSPC, 'No space left on device')
        original(self, *args, **kwargs)

    return write


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_output_disk_fills_up_while_writing_the_bag(
    runs, tmp_path, cli, monkeypatch, storage: str
) -> None:
    # The first frame writes 2 messages (odometry, TF), each registered one 4 (relative,
    # odometry, TF, overlap): the disk fills half-way through the third frame.
    monkeypatch.setattr(Writer, 'write', _failing_after(2 + 4 + 2))
    code, err = cli(runs[storage] / 'bag', tmp_path / 'out')
    monkeypatch.undo()
    assert code == 1 and 'cannot write the output bag' in err and 'No space left' in err
    found = readable_outputs(tmp_path / 'out')
    assert found['/register_node/odometry'] >= 2
    assert found['tum'] == found['summary frames'] == 2
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert 'No space left' in summary['error']


def test_output_disk_full_for_the_summary(runs, tmp_path, cli, monkeypatch) -> None:
    original = Path.write_text

    def write_text(self: Path, *args: Any, **kwargs: Any) -> int:
        if self.name == 'summary.json':
            raise OSError(errno.ENOSPC, 'No space left on device')
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Path, 'write_text', write_text)
    code, err = cli(runs['sqlite3'] / 'bag', tmp_path / 'out')
    monkeypatch.undo()
    assert code == 1 and 'cannot write the outputs in' in err and 'No space left' in err
    found = readable_outputs(tmp_path / 'out')
    assert found['/register_node/odometry'] == found['tum'] == NUM_FRAMES


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_simulator_disk_fills_up(tmp_path, monkeypatch, storage: str) -> None:
    from ropnet_core.errors import DatasetError

    monkeypatch.setattr(Writer, 'write', _failing_after(5))
    with pytest.raises(
        DatasetError, match='cannot write the bag .*No space left.*the 2 complete frames'
    ):
        write_simulation(
            tmp_path / 'sim',
            num_frames=4,
            seed=1,
            storage=storage,
            scenario=turntable_scenario(1, DepthCamera(width=32, height=24)),
        )
    monkeypatch.undo()
    with Reader(tmp_path / 'sim' / 'bag') as reader:
        assert sum(1 for _ in reader.messages()) == 5
    assert len(read_tum(tmp_path / 'sim' / 'ground_truth.tum')) == 2
    assert not (tmp_path / 'sim' / 'simulation.json').exists()


def test_simulator_cli_exits_1_when_the_disk_fills_up(tmp_path, monkeypatch, capsys) -> None:
    import ropnet_ros.simulate as simulate_module

    monkeypatch.setattr(
        simulate_module,
        'make_scenario',
        lambda *args, **kwargs: turntable_scenario(1, DepthCamera(width=32, height=24)),
    )
    monkeypatch.setattr(Writer, 'write', _failing_after(3))
    code = simulate_module.main(
        [
            '--scene',
            'turntable',
            '--frames',
            '3',
            '--no-progress',
            '--output',
            str(tmp_path / 'sim'),
        ]
    )
    assert code == 1
    assert 'ropnet-simulate: error: cannot write the bag' in capsys.readouterr().err
