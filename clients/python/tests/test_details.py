"""Client.stream_levels in details mode and with bits (issue 25): the call goes over the client's
own gRPC channel and its messages to libmps_client's decoder (native.Decoder), so that the
levels are the C API's, bit for bit, with or without a box, lossless or quantized, followed."""

import ctypes
import os
import shutil
import tempfile
import unittest

import grpc
import numpy as np

from mps_client import Client, MpsError, native
from mps_client._pb import mps_pb2
from server_process import ServerProcess, bumpy_sphere

POINTS = 3000
BOX = (-0.3, -2, -2, 0.5, 0.2, 2)  # cuts the sphere through its levels
OUTSIDE = (9, 9, 9, 10, 10, 10)


def inside(positions: np.ndarray, box) -> np.ndarray:
    """The rows of `positions` inside the closed box, in order (without the server's code)."""
    box = np.asarray(box, dtype=np.float64)
    return positions[np.all((positions >= box[:3]) & (positions <= box[3:]), axis=1)]


def assert_same_levels(test, got, expected):
    """Same levels, versions, positions and normals, bit for bit."""
    test.assertEqual([(l.version, l.level) for l in got], [(l.version, l.level) for l in expected])
    for g, e in zip(got, expected):
        np.testing.assert_array_equal(g.positions, e.positions)
        if e.normals is None:
            test.assertIsNone(g.normals)
        else:
            np.testing.assert_array_equal(g.normals, e.normals)


class DetailsOverTheClientsChannel(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)
        cls.id = cls.client.upload(bumpy_sphere(POINTS), name="sphere").id
        cls.client.analyze(cls.id, levels=3)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        assert cls.server.stop() == 0, "the server did not stop cleanly"

    def native(self, **options):
        return list(native.stream_levels(self.server.address, self.id, **options))

    def test_lossless_details_are_the_points_levels_bit_for_bit(self):
        # The reference: every level as float64 points, decoded in Python without mps_core.
        expected = list(self.client.stream_levels(self.id))
        got = list(self.client.stream_levels(self.id, mode="details"))
        self.assertEqual([l.level for l in got], [0, 1, 2])
        assert_same_levels(self, got, expected)

    def test_quantized_details_are_the_c_apis_bit_for_bit(self):
        got = list(self.client.stream_levels(self.id, mode="details", bits=12))
        assert_same_levels(self, got, self.native(mode="details", position_bits=12))
        # ... and quantized: not the stored values, within the quantization's bound.
        finest = self.client.fetch_level(self.id).positions
        side = float(np.max(finest.max(axis=0) - finest.min(axis=0)))
        error = np.sqrt(np.mean(np.sum((got[-1].positions - finest) ** 2, axis=1)))
        self.assertGreater(error, 0)
        self.assertLess(error / side, 4.0 / 2 ** 12)
        grouped = list(self.client.stream_levels(self.id, mode="details", bits=12,
                                                 any_order=True))
        assert_same_levels(self, grouped,
                           self.native(mode="details", position_bits=12, any_order=True))

    def test_a_lossless_details_box_is_the_hierarchys_points_inside_it(self):
        finest = self.client.fetch_level(self.id).positions
        got = list(self.client.stream_levels(self.id, mode="details", box=BOX))
        np.testing.assert_array_equal(got[-1].positions, inside(finest, BOX))
        self.assertGreater(len(got[-1].positions), 0)
        self.assertLess(len(got[-1].positions), len(finest))
        assert_same_levels(self, got, self.native(mode="details", lossless=True, box=BOX))

    def test_a_quantized_details_box_is_the_c_apis_bit_for_bit(self):
        got = list(self.client.stream_levels(self.id, mode="details", bits=12, box=BOX))
        assert_same_levels(self, got, self.native(mode="details", position_bits=12, box=BOX))
        whole = list(self.client.stream_levels(self.id, mode="details", bits=12))
        # The target level is the whole quantized stream's points inside the box (mps.proto).
        np.testing.assert_array_equal(got[-1].positions, inside(whole[-1].positions, BOX))

    def test_a_box_outside_the_model_streams_empty_levels(self):
        for bits in (None, 12):
            got = list(self.client.stream_levels(self.id, mode="details", bits=bits,
                                                 box=OUTSIDE))
            self.assertEqual([(l.level, len(l.positions)) for l in got], [(0, 0), (1, 0), (2, 0)])

    def test_quantized_points_are_draco_decoded_by_the_library(self):
        got = list(self.client.stream_levels(self.id, bits=11))
        assert_same_levels(self, got, self.native(mode="points", position_bits=11))
        boxed = list(self.client.stream_levels(self.id, bits=11, box=BOX, any_order=True))
        assert_same_levels(self, boxed, self.native(mode="points", position_bits=11, box=BOX,
                                                    any_order=True))

    def test_errors_keep_their_status_codes_and_the_servers_reason(self):
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels("h999", mode="details"))
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
        self.assertEqual(e.exception.info.reason, "HIERARCHY_NOT_FOUND")
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels(self.id, mode="details", bits=31))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        with self.assertRaises(MpsError) as e:  # grouped details over a region: not supported
            list(self.client.stream_levels(self.id, mode="details", bits=12, any_order=True,
                                           box=BOX))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels(self.id, mode="details", box=(1, 0, 0, 0, 1, 1)))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        with self.assertRaises(ValueError):
            self.client.stream_levels(self.id, mode="details", dtype=np.float32)
        with self.assertRaises(ValueError):
            self.client.stream_levels(self.id, mode="nothing")
        # Without the library, details mode says what to build (raw points mode needs none).
        with self.assertRaises(native.LibraryNotFound) as e:
            list(self.client.stream_levels(self.id, mode="details",
                                           library="/nonexistent/libmps_client.so.2"))
        self.assertIn("cmake --build build --target mps_python", str(e.exception))


class Attributes(unittest.TestCase):
    """Channels travel through the client's decoded path too (issue 26's selection)."""

    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)
        positions = bumpy_sphere(POINTS)
        jitter = (np.arange(POINTS) * 7919) % 9  # so that neighbours differ
        cls.colour = np.clip((positions + 1.2) * 100 + jitter[:, None], 0, 255).astype(np.uint8)
        cls.folder = tempfile.mkdtemp()
        path = os.path.join(cls.folder, "coloured.ply")
        with open(path, "w") as f:
            f.write("ply\nformat ascii 1.0\nelement vertex %d\n" % POINTS)
            f.write("property double x\nproperty double y\nproperty double z\n")
            f.write("property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
            for p, c in zip(positions, cls.colour):
                f.write("%r %r %r %d %d %d\n" % (p[0], p[1], p[2], c[0], c[1], c[2]))
        cls.id = cls.client.upload_file(path).id
        cls.client.analyze(cls.id, levels=3)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        shutil.rmtree(cls.folder, ignore_errors=True)
        assert cls.server.stop() == 0, "the server did not stop cleanly"

    def test_colours_arrive_in_both_modes_as_the_c_api_gives_them(self):
        points = list(self.client.stream_levels(self.id, attributes="positions,colors"))
        np.testing.assert_array_equal(points[-1].attributes["color"], self.colour)
        self.assertEqual(points[-1].attributes["color"].dtype, np.uint8)
        details = list(self.client.stream_levels(self.id, mode="details", attributes=["all"]))
        expected = list(native.stream_levels(self.server.address, self.id, mode="details",
                                             lossless=True, attributes="all"))
        assert_same_levels(self, details, expected)
        for p, d, e in zip(points, details, expected):
            self.assertEqual(list(d.attributes), ["color"])
            np.testing.assert_array_equal(d.attributes["color"], e.attributes["color"])
            np.testing.assert_array_equal(d.attributes["color"], p.attributes["color"])
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels(self.id, attributes="albedo"))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)


class FollowingInDetailsMode(unittest.TestCase):
    """Each test on its own hierarchy, so that versions are known."""

    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        assert cls.server.stop() == 0, "the server did not stop cleanly"

    def analysed(self) -> str:
        id = self.client.upload(bumpy_sphere(POINTS)).id
        self.client.analyze(id, levels=3)
        return id

    def test_a_details_follower_synthesizes_each_version_as_a_fresh_stream(self):
        id = self.analysed()
        stream = self.client.stream_levels(id, mode="details", follow=True)
        first = [next(stream) for _ in range(3)]
        assert_same_levels(self, first, list(self.client.stream_levels(id)))
        self.client.deform(id, 0, np.hstack([np.eye(3), [[0], [0], [0.1]]]), center=[1, 0, 0],
                           radius=0.5, expected_version=1)
        second = [next(stream) for _ in range(3)]
        stream.close()  # cancels the call
        self.assertEqual([l.version for l in second], [2, 2, 2])
        assert_same_levels(self, second, list(self.client.stream_levels(id)))
        self.assertFalse(np.array_equal(second[-1].positions, first[-1].positions))
        # An older version still held streams as it was (StreamLevelsRequest.version).
        assert_same_levels(self, list(self.client.stream_levels(id, mode="details", version=1)),
                           first)

    def test_a_details_box_follower_gets_the_versions_that_reach_it(self):
        # Which versions the server skips for a region is region_details_test's
        # (AFollowerGetsTheEditsThatReachTheClosureAndNotTheOthers); here the follower holds,
        # after an edit far from its box and one inside it, a fresh stream of the last version.
        id = self.analysed()
        box = (0.55, -2, -2, 2, 2, 2)
        stream = self.client.stream_levels(id, mode="details", box=box, follow=True)
        first = [next(stream) for _ in range(3)]
        self.assertEqual([l.version for l in first], [1, 1, 1])
        lift = np.hstack([np.eye(3), [[0], [0], [0.05]]])
        self.client.deform(id, 0, lift, center=[-1, 0, 0], radius=0.25, expected_version=1)
        self.client.deform(id, 0, lift, center=[1, 0, 0], radius=0.25, expected_version=2)
        last = [next(stream) for _ in range(3)]
        stream.close()
        self.assertEqual([l.version for l in last], [3, 3, 3])
        assert_same_levels(self, last, list(self.client.stream_levels(id, mode="details",
                                                                      box=box)))
        finest = self.client.fetch_level(id).positions
        np.testing.assert_array_equal(last[-1].positions, inside(finest, box))


    def test_a_box_follower_with_deltas_holds_each_version_for_fewer_bytes(self):
        # Issue 25: a region follower's deltas are the changed points of the box's part of each
        # level (region_delta_test); the library applies them, so the levels yielded are whole.
        id = self.analysed()
        box = (-0.2, -2, -2, 2, 2, 2)
        stream = self.client.stream_levels(id, box=box, follow=True, deltas=True)
        first = [next(stream) for _ in range(3)]
        # An edit of the finest level inside the box moves a few of its points, nothing else.
        self.client.deform(id, 2, np.hstack([np.eye(3), [[0], [0], [0.03]]]), center=[1, 0, 0],
                           radius=0.2, expected_version=1)
        second = [next(stream) for _ in range(3)]
        stream.close()
        fresh = list(self.client.stream_levels(id, box=box))
        self.assertEqual([l.version for l in second], [2, 2, 2])
        assert_same_levels(self, second, fresh)
        self.assertFalse(np.array_equal(second[-1].positions, first[-1].positions))
        sent = sum(l.payload_bytes for l in second)
        self.assertLess(2 * sent, sum(l.payload_bytes for l in first))
        with self.assertRaises(ValueError):
            self.client.stream_levels(id, deltas=True)  # without follow


class TheDecoder(unittest.TestCase):
    """native.Decoder (mps_decoder_add) refuses what does not decode, and keeps refusing."""

    def test_garbage_and_a_chunk_without_its_header_are_data_loss(self):
        with native.Decoder() as decoder:
            with self.assertRaises(MpsError) as e:
                decoder.add(b"\xff\xff\xff")
            self.assertEqual(e.exception.code, grpc.StatusCode.DATA_LOSS)
            self.assertIn("does not parse", e.exception.details)
            with self.assertRaises(MpsError):  # the decoder keeps its status
                decoder.add(b"")
        chunk = mps_pb2.StreamLevelsResponse(version=1)
        chunk.chunk.level = 0
        chunk.chunk.chunk_count = 1
        with native.Decoder() as decoder:
            with self.assertRaises(MpsError) as e:
                decoder.add(chunk.SerializeToString())
            self.assertEqual(e.exception.code, grpc.StatusCode.DATA_LOSS)

    def test_a_decoder_has_no_call_to_read(self):
        lib = native.load()
        stream = ctypes.c_void_p()
        self.assertEqual(lib.mps_decoder_open(ctypes.byref(stream)), 0)
        try:
            level = native._Level()
            self.assertEqual(lib.mps_stream_next(stream, ctypes.byref(level)), -1)
            self.assertEqual(lib.mps_stream_status(stream), grpc.StatusCode.INVALID_ARGUMENT.value[0])
        finally:
            lib.mps_stream_close(stream)


if __name__ == "__main__":
    unittest.main()
