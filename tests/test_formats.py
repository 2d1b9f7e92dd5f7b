import cv2
import numpy as np
import pytest

from sgprep.errors import DataError
from sgprep.io.images import color_size, decode_color, decode_pgm16, encode_jpeg, encode_png, encode_pgm16
from sgprep.io.obj import read_obj, write_obj
from sgprep.io.ply import read_ply, write_ply
from sgprep.io.sens import SensFile, SensHeader, write_sens


def _mesh():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f


@pytest.mark.parametrize("binary", [False, True])
def test_ply_round_trip(tmp_path, binary):
    v, f = _mesh()
    ids = np.array([0, 7, 7, 65535], np.uint16)
    write_ply(tmp_path / "m.ply", [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2]), ("objectId", ids)], f, binary)
    ply = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(ply.points, v)
    np.testing.assert_array_equal(ply.vertex["objectId"], ids)
    assert ply.vertex["objectId"].dtype == np.uint16
    np.testing.assert_array_equal(ply.faces, f)
    assert ply.properties == [("x", "float"), ("y", "float"), ("z", "float"), ("objectId", "ushort")]


@pytest.mark.parametrize("layout", ["lines", "double spaces", "crlf and blank lines", "one token per line"])
def test_ascii_ply_reads_the_same_whatever_its_whitespace(tmp_path, layout):
    # pyarrow's CSV reader takes the one-row-per-line layout; any other falls back to tokenizing
    rng = np.random.default_rng(0)
    v = rng.normal(size=(500, 3)).astype(np.float32)
    ids = rng.integers(0, 65535, 500).astype(np.uint16)
    f = rng.integers(0, 500, (900, 3))
    path = tmp_path / "m.ply"
    write_ply(path, [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2]), ("objectId", ids)], f)
    reference = read_ply(path)
    head, body = path.read_bytes().split(b"end_header\n")
    body = {"lines": body, "double spaces": body.replace(b" ", b"  "),
            "crlf and blank lines": body.replace(b"\n", b"\r\n\n"), "one token per line": body.replace(b" ", b"\n")}[layout]
    path.write_bytes(head + b"end_header\n" + body)
    ply = read_ply(path)
    for name in reference.vertex:
        np.testing.assert_array_equal(ply.vertex[name], reference.vertex[name])
    np.testing.assert_array_equal(ply.faces, reference.faces)


@pytest.mark.parametrize("binary", [False, True])
def test_truncated_ply_names_the_file(tmp_path, binary):
    v, f = _mesh()
    path = tmp_path / "m.ply"
    write_ply(path, [("x", v[:, 0]), ("y", v[:, 1]), ("z", v[:, 2])], f, binary)
    path.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(DataError, match="truncated") as err:
        read_ply(path)
    assert err.value.path == path


def test_obj_round_trip_keeps_indices(tmp_path):
    v, f = _mesh()
    write_obj(tmp_path / "m.obj", v, f, np.zeros((4, 2)), "m.mtl")
    v2, f2 = read_obj(tmp_path / "m.obj")
    np.testing.assert_allclose(v2, v)
    np.testing.assert_array_equal(f2, f)


def test_pgm16_round_trip_is_big_endian_and_opencv_compatible():
    import cv2

    depth = (np.arange(172 * 224, dtype=np.uint32) * 7 % 65536).astype(np.uint16).reshape(172, 224)
    data = encode_pgm16(depth)
    assert data.startswith(b"P5\n# data values are 16-bit")
    np.testing.assert_array_equal(decode_pgm16(data), depth)
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), depth)


def _header(n):
    k = np.diag([500.0, 500.0, 1, 1])
    return SensHeader("test", k, np.eye(4), k, np.eye(4), 2, 1, 8, 6, 4, 3, 1000.0, n)


def test_sens_round_trip(tmp_path):
    import cv2

    frames = []
    for i in range(3):
        jpeg = cv2.imencode(".jpg", np.full((6, 8, 3), 40 * i, np.uint8))[1].tobytes()
        pose = np.eye(4)
        pose[:3, 3] = i
        frames.append((pose, jpeg, np.full((3, 4), 100 + i, np.uint16)))
    frames[1] = (np.full((4, 4), -np.inf), frames[1][1], frames[1][2])
    write_sens(tmp_path / "s.sens", _header(3), frames)
    sens = SensFile(tmp_path / "s.sens")
    assert sens.header.num_frames == 3 and sens.header.color_width == 8 and sens.header.depth_height == 3
    np.testing.assert_array_equal(sens.poses[2][:3, 3], [2, 2, 2])
    assert np.isinf(sens.poses[1]).all()
    np.testing.assert_array_equal(sens.depth(2), np.full((3, 4), 102))
    assert sens.color(0).shape == (6, 8, 3)


def test_truncated_sens_reports_the_frame(tmp_path):
    import cv2

    jpeg = cv2.imencode(".jpg", np.zeros((6, 8, 3), np.uint8))[1].tobytes()
    write_sens(tmp_path / "s.sens", _header(2), [(np.eye(4), jpeg, np.zeros((3, 4), np.uint16))] * 2)
    path = tmp_path / "s.sens"
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(DataError, match="truncated inside frame 1"):
        SensFile(path)


@pytest.mark.parametrize("encode", [encode_jpeg, encode_png])
def test_colour_size_reads_the_header_as_decoding_would(encode):
    img = np.random.default_rng(0).integers(0, 255, (37, 53, 3)).astype(np.uint8)
    data = encode(img)
    assert color_size(data) == decode_color(data).shape[:2] == (37, 53)
    for bad in (b"", data[: len(data) // 2], data[:2] + bytes(200) + data[-2:]):
        with pytest.raises(ValueError):
            color_size(bad)
        with pytest.raises(ValueError):
            decode_color(bad)


@pytest.mark.parametrize("params", [[], [cv2.IMWRITE_JPEG_QUALITY, 100], [cv2.IMWRITE_JPEG_RST_INTERVAL, 3],
                                    [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]],
                         ids=["420", "q100", "restarts", "444"])
def test_every_valid_jpeg_layout_decodes_as_opencv_does_and_a_corrupt_body_is_refused(params):
    img = np.random.default_rng(1).integers(0, 256, (67, 93, 3)).astype(np.uint8)
    for image in (img, img[:, :, 0]):  # colour (interleaved scan) and grey (one component)
        data = cv2.imencode(".jpg", image, params)[1].tobytes()
        opencv = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(decode_color(data), opencv)
        mid = len(data) // 2
        for patch in (bytes(32), np.random.default_rng(2).integers(0, 256, 32).astype(np.uint8).tobytes()):
            bad = data[:mid] + patch + data[mid + 32:]  # header and end marker intact: OpenCV decodes it
            assert cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_UNCHANGED) is not None
            with pytest.raises(ValueError, match="Corrupt JPEG data"):
                decode_color(bad)


def test_sens_header_counts_are_checked_against_the_file_size(tmp_path):
    import struct

    jpeg = cv2.imencode(".jpg", np.zeros((6, 8, 3), np.uint8))[1].tobytes()
    write_sens(tmp_path / "s.sens", _header(2), [(np.eye(4), jpeg, np.zeros((3, 4), np.uint16))] * 2)
    data = bytearray((tmp_path / "s.sens").read_bytes())
    frames_at = 12 + int.from_bytes(data[4:12], "little") + 256 + 28
    data[frames_at:frames_at + 8] = struct.pack("<Q", 1 << 40)  # would be 128 TiB of poses
    (tmp_path / "s.sens").write_bytes(bytes(data))
    with pytest.raises(DataError, match="claims 1099511627776 frames"):
        SensFile(tmp_path / "s.sens")


def test_a_frame_file_larger_than_its_header_allows_is_never_read(tmp_path):
    from sgprep.io.files import read_regular

    jpeg = encode_jpeg(np.zeros((54, 96, 3), np.uint8))
    (tmp_path / "ok.jpg").write_bytes(jpeg)
    assert read_regular(tmp_path / "ok.jpg", bounded=True) == jpeg
    (tmp_path / "bomb.jpg").write_bytes(jpeg[:-2] + bytes(1 << 20) + b"\xff\xd9")  # 96×54×3 pixels hold 15 KB
    with pytest.raises(DataError, match="more than its header allows"):
        read_regular(tmp_path / "bomb.jpg", bounded=True)
    import os

    os.mkfifo(tmp_path / "fifo.jpg")
    with pytest.raises(DataError, match="not a regular file"):  # and never blocks
        read_regular(tmp_path / "fifo.jpg", bounded=True)
