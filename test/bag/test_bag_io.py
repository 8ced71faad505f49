"""drisf_ros.bag.io: writing and reading rosbag2 mcap/sqlite3 and ROS 1, damaged files, overwrite rules."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from drisf_ros.bag.io import (
    STORAGES,
    BagReadError,
    BagTruncatedError,
    BagWriteError,
    BagWriter,
    bag_storage,
    looks_like_bag,
    open_bag,
)
from msg_adapters.image import array_to_compressed_image, array_to_image, compressed_to_array, image_to_array
from msg_adapters.stamps import header_stamp_ns, make_header

TOPIC = '/cam/left/image_rect'


def _bag_path(tmp_path: Path, storage: str, name: str = 'bag') -> Path:
    return tmp_path / (name + ('.bag' if storage == 'ros1' else ''))


def _images(n: int, h: int = 40, w: int = 60) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _write(path: Path, storage: str, images: list[np.ndarray], *, compressed_every: int = 0) -> None:
    with BagWriter(path, storage=storage) as w:
        for k, img in enumerate(images):
            stamp = 1_000_000_000 + k * 100_000_000
            header = make_header(stamp, 'cam', types=w.typestore)
            w.write(TOPIC, array_to_image(img, 'rgb8', header, types=w.typestore), stamp)
            if compressed_every and k % compressed_every == 0:
                w.write(TOPIC + '/compressed', array_to_compressed_image(img, header, 'png', types=w.typestore), stamp)


def _storage_file(path: Path) -> Path:
    if path.is_file():
        return path
    return next(f for f in path.iterdir() if f.suffix in ('.mcap', '.db3'))


@pytest.mark.parametrize('storage', STORAGES)
def test_round_trip_every_storage(tmp_path, storage):
    images = _images(5)
    path = _bag_path(tmp_path, storage)
    _write(path, storage, images, compressed_every=2)
    assert bag_storage(path) == storage
    assert looks_like_bag(path)
    with open_bag(path) as bag:
        assert bag.recovered is None
        assert bag.topics == {TOPIC: 'sensor_msgs/msg/Image', TOPIC + '/compressed': 'sensor_msgs/msg/CompressedImage'}
        assert bag.counts == {TOPIC: 5, TOPIC + '/compressed': 3}
        raw = [m for m in bag.messages([TOPIC])]
        assert [m.index for m in raw] == list(range(5))
        assert [m.timestamp for m in raw] == [1_000_000_000 + k * 100_000_000 for k in range(5)]
        for m, img in zip(raw, images):
            msg = bag.deserialize(m)
            assert header_stamp_ns(msg) == m.timestamp
            assert msg.header.frame_id == 'cam'
            np.testing.assert_array_equal(image_to_array(msg), img)
        comp = [bag.deserialize(m) for m in bag.messages([TOPIC + '/compressed'])]
        for msg, img in zip(comp, images[::2]):
            np.testing.assert_array_equal(compressed_to_array(msg), img)


def test_mcap_is_readable_by_the_mcap_package_with_messages_beyond_a_chunk(tmp_path):
    from mcap.reader import make_reader

    # 2.4 MB per message, above the 1 MiB rosbags chunk threshold: each lies whole in one chunk.
    big = [np.full((800, 1000, 3), k, np.uint8) for k in range(3)]
    path = tmp_path / 'big'
    with BagWriter(path) as w:
        for k, img in enumerate(big):
            stamp = (k + 1) * 100_000_000
            w.write(TOPIC, array_to_image(img, 'rgb8', make_header(stamp, 'cam', types=w.typestore),
                                          types=w.typestore), stamp)
    assert w.largest_message > 2_400_000
    with open_bag(path) as bag:
        ours = [bytes(m.data) for m in bag.messages()]
    with _storage_file(path).open('rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 3
        got = [(ch.topic, sch.name, bytes(msg.data)) for sch, ch, msg in reader.iter_messages()]
        chunks = list(summary.chunk_indexes)
    assert [(t, n) for t, n, _ in got] == [(TOPIC, 'sensor_msgs/msg/Image')] * 3
    assert [d for _, _, d in got] == ours
    # Every chunk holds a whole message: the chunks are larger than the largest one.
    assert all(c.uncompressed_size > w.largest_message for c in chunks)


@pytest.mark.parametrize('storage', ['mcap', 'ros1'])
def test_truncated_file_yields_what_precedes_the_cut_and_says_where(tmp_path, storage):
    images = _images(30, 200, 300)  # 180 kB each: several 1 MiB chunks
    path = _bag_path(tmp_path, storage)
    _write(path, storage, images)
    f = _storage_file(path)
    size = f.stat().st_size
    with f.open('r+b') as fh:
        fh.truncate(size * 6 // 10)
    with open_bag(path) as bag:
        assert bag.recovered is not None and 'scanning' in bag.recovered
        got = []
        with pytest.raises(BagTruncatedError) as info:
            for m in bag.messages():
                got.append(image_to_array(bag.deserialize(m)))
    err = info.value
    assert 0 < len(got) < 30
    assert err.messages_read == len(got)
    assert 0 < err.offset <= size * 6 // 10 == err.size
    assert f'ends at byte {err.offset}' in str(err) and str(f) in str(err)
    # Complete chunks only: the messages that did come out are the first ones, intact.
    for a, b in zip(got, images):
        np.testing.assert_array_equal(a, b)


def test_unfinished_rosbag2_without_metadata_is_scanned(tmp_path):
    images = _images(12, 200, 300)
    path = tmp_path / 'bag'
    _write(path, 'mcap', images)
    # What a killed writer leaves: no metadata.yaml, no summary or footer at the end of the file.
    (path / 'metadata.yaml').unlink()
    f = _storage_file(path)
    with f.open('r+b') as fh:
        fh.truncate(f.stat().st_size - 200)
    assert bag_storage(path) == 'mcap'
    with open_bag(path) as bag:
        assert 'metadata.yaml' in bag.recovered
        assert bag.topics == {TOPIC: 'sensor_msgs/msg/Image'}
        n = 0
        with pytest.raises(BagTruncatedError):
            for m in bag.messages():
                np.testing.assert_array_equal(image_to_array(bag.deserialize(m)), images[n])
                n += 1
    assert n == 12  # the cut fell in the index after the last chunk: every message survived


def test_unreadable_inputs_give_bag_read_errors(tmp_path):
    with pytest.raises(BagReadError, match='does not exist'):
        open_bag(tmp_path / 'missing')
    (tmp_path / 'empty_dir').mkdir()
    with pytest.raises(BagReadError, match='not a rosbag2 bag'):
        open_bag(tmp_path / 'empty_dir')
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not a bag at all, just text')
    with pytest.raises(BagReadError, match='unknown bag format'):
        open_bag(junk)
    # A sqlite3 bag cut in half: sqlite refuses it, and the error names the file.
    path = tmp_path / 'sq'
    _write(path, 'sqlite3', _images(20, 100, 100))
    db = _storage_file(path)
    with db.open('r+b') as fh:
        fh.truncate(db.stat().st_size // 2)
    with pytest.raises(BagReadError, match='sq'):
        with open_bag(path) as bag:
            for m in bag.messages():
                bag.deserialize(m)


def test_writer_never_overwrites_without_permission_and_never_deletes_non_bags(tmp_path):
    path = tmp_path / 'out'
    _write(path, 'mcap', _images(1))
    with pytest.raises(BagWriteError, match='exists already'):
        BagWriter(path).open()
    with BagWriter(path, overwrite=True) as w:
        w.write(TOPIC, array_to_image(np.zeros((2, 2), np.uint8), 'mono8', make_header(5, 'x', types=w.typestore),
                                      types=w.typestore), 5)
    with open_bag(path) as bag:
        assert bag.counts == {TOPIC: 1}
    precious = tmp_path / 'precious'
    precious.mkdir()
    (precious / 'notes.txt').write_text('keep me')
    with pytest.raises(BagWriteError, match='does not look like a bag'):
        BagWriter(precious, overwrite=True).open()
    assert (precious / 'notes.txt').read_text() == 'keep me'


def test_writer_rejects_a_second_type_on_a_topic_and_non_rosbags_messages(tmp_path):
    with BagWriter(tmp_path / 'b') as w:
        header = make_header(1, 'x', types=w.typestore)
        w.write(TOPIC, array_to_image(np.zeros((2, 2), np.uint8), 'mono8', header, types=w.typestore), 1)
        with pytest.raises(BagWriteError, match='registered as sensor_msgs/msg/Image'):
            w.write(TOPIC, header, 2)
        with pytest.raises(BagWriteError, match='not a rosbags message'):
            w.write('/other', object(), 3)


def test_scan_of_a_copy_equals_the_indexed_read(tmp_path):
    # The sequential scan and the indexed reader agree byte for byte on a complete file.
    path = tmp_path / 'b'
    _write(path, 'mcap', _images(8, 120, 160))
    copy = tmp_path / 'copy'
    copy.mkdir()
    shutil.copy(_storage_file(path), copy / 'copy.mcap')  # no metadata.yaml: forces the scan
    with open_bag(path) as a, open_bag(copy) as b:
        assert b.recovered is not None
        da = [(m.topic, m.timestamp, bytes(m.data)) for m in a.messages()]
        db = [(m.topic, m.timestamp, bytes(m.data)) for m in b.messages()]
    assert da == db and len(da) == 8


def test_corrupt_chunk_gives_an_error_naming_the_bag_and_the_last_message(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / 'b'
    _write(path, 'mcap', _images(30, 200, 300))
    f = _storage_file(path)
    with f.open('rb') as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    # The length of the first message record inside the second chunk: the chunk's records start after
    # opcode, record length, start/end time, uncompressed size, crc, '' compression and compressed size.
    with f.open('r+b') as fh:
        fh.seek(chunks[1].chunk_start_offset + 1 + 8 + 24 + 4 + 4 + 8 + 1)
        fh.write((2**40).to_bytes(8, 'little'))
    n = 0
    with pytest.raises(BagReadError) as info:
        with open_bag(path) as bag:
            for m in bag.messages():
                image_to_array(bag.deserialize(m))
                n += 1
    assert info.value.messages_read == n > 0
    assert str(path) in str(info.value) and f'after {n} messages' in str(info.value)
