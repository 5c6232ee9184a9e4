"""Details mode from Python through libmps_client (ctypes), against a real mps-server."""

import os
import shutil
import tempfile
import unittest

import grpc
import numpy as np

from mps_client import Client, MpsError, native
from server_process import ServerProcess, bumpy_sphere

POINTS = 3000


class FindingTheLibrary(unittest.TestCase):
    """ctest runs these without MPS_CLIENT_LIBRARY: the package finds the library its build made."""

    def setUp(self):
        self.saved = os.environ.pop("MPS_CLIENT_LIBRARY", None)

    def tearDown(self):
        os.environ.pop("MPS_CLIENT_LIBRARY", None)
        if self.saved is not None:
            os.environ["MPS_CLIENT_LIBRARY"] = self.saved

    def test_the_built_library_is_found_without_the_environment(self):
        lib = native.load()
        self.assertEqual(lib._name, native._built_library())
        self.assertTrue(os.path.isfile(lib._name), lib._name)
        self.assertEqual(lib.mps_client_api_version(), native.API_VERSION)

    def test_a_missing_library_says_what_to_build_and_what_to_set(self):
        os.environ["MPS_CLIENT_LIBRARY"] = "/nonexistent/libmps_client.so.2"
        with self.assertRaises(native.LibraryNotFound) as e:
            native.load()
        message = str(e.exception)
        self.assertIn("/nonexistent/libmps_client.so.2 ($MPS_CLIENT_LIBRARY)", message)
        self.assertIn("cmake --build build --target mps_python", message)
        self.assertIn("MPS_CLIENT_LIBRARY", message)
        self.assertIsInstance(e.exception, OSError)  # what ctypes raised before

    def test_without_a_recorded_build_the_loader_path_is_tried_and_named(self):
        original = (native._built_library, native.SONAME)
        native._built_library = lambda: "/nonexistent/build/libmps_client.so.2.0.0"
        native.SONAME = "libmps_client_absent_for_the_test.so.2"
        try:
            with self.assertRaises(native.LibraryNotFound) as e:
                native.load()
        finally:
            native._built_library, native.SONAME = original
        message = str(e.exception)
        self.assertIn("/nonexistent/build/libmps_client.so.2.0.0 (the build that made this "
                      "package)", message)
        self.assertIn("libmps_client_absent_for_the_test.so.2 (the loader's path)", message)


class NativeDetailsMode(unittest.TestCase):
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

    def test_lossless_details_synthesize_every_level_bit_for_bit(self):
        # The reference: every level as float64 points over gRPC, no mps_core involved.
        expected = list(self.client.stream_levels(self.id))
        got = list(native.stream_levels(self.server.address, self.id, mode="details",
                                        lossless=True))
        self.assertEqual([l.level for l in got], [0, 1, 2])
        self.assertEqual(len(got), len(expected))
        for e, g in zip(expected, got):
            self.assertEqual(g.version, 1)
            np.testing.assert_array_equal(g.positions, e.positions)
            np.testing.assert_array_equal(g.normals, e.normals)

    def test_quantized_details_stay_within_the_quantization_bound(self):
        finest = self.client.fetch_level(self.id)
        got = list(native.stream_levels(self.server.address, self.id, mode="details",
                                        position_bits=14))
        side = float(np.max(finest.positions.max(axis=0) - finest.positions.min(axis=0)))
        error = np.sqrt(np.mean(np.sum((got[-1].positions - finest.positions) ** 2, axis=1)))
        self.assertLess(error / side, 4.0 / 2 ** 14)

    def test_points_mode_and_one_level(self):
        got = list(native.stream_levels(self.server.address, self.id, mode="points",
                                        lossless=True, start=1, target=1))
        self.assertEqual(len(got), 1)
        np.testing.assert_array_equal(got[0].positions,
                                      self.client.fetch_level(self.id, 1).positions)

    def test_a_box_streams_the_points_inside_it(self):
        # The finest level exactly the points inside the box (lossless), as the gRPC client
        # streams them; a box outside the model gives empty levels; a bad box INVALID_ARGUMENT.
        finest = self.client.fetch_level(self.id).positions
        box = (-0.3, -2, -2, 0.5, 0.2, 2)
        inside = finest[np.all((finest >= box[:3]) & (finest <= box[3:]), axis=1)]
        got = list(native.stream_levels(self.server.address, self.id, mode="points",
                                        lossless=True, box=box))
        np.testing.assert_array_equal(got[-1].positions, inside)
        via_grpc = list(self.client.stream_levels(self.id, box=box))
        for g, e in zip(got, via_grpc):
            np.testing.assert_array_equal(g.positions, e.positions)
        outside = list(native.stream_levels(self.server.address, self.id, mode="points",
                                            box=(9, 9, 9, 10, 10, 10)))
        self.assertEqual([len(l.positions) for l in outside], [0, 0, 0])
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, self.id, mode="points",
                                      box=(1, 0, 0, 0, 1, 1)))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)

    def test_a_box_in_details_mode_synthesizes_the_points_inside_it(self):
        # The C library's synthesis of a lossless details region stream keeps the finest level's
        # points inside the box: exactly the hierarchy's (mps.proto StreamRegion).
        finest = self.client.fetch_level(self.id).positions
        box = (-0.3, -2, -2, 0.5, 0.2, 2)
        inside = finest[np.all((finest >= box[:3]) & (finest <= box[3:]), axis=1)]
        got = list(native.stream_levels(self.server.address, self.id, mode="details",
                                        lossless=True, box=box))
        np.testing.assert_array_equal(got[-1].positions, inside)
        outside = list(native.stream_levels(self.server.address, self.id, mode="details",
                                            box=(9, 9, 9, 10, 10, 10)))
        self.assertEqual([len(l.positions) for l in outside], [0, 0, 0])
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, self.id, mode="details",
                                      any_order=True, box=box))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)

    def test_errors_keep_their_status_codes(self):
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, "h999", mode="details"))
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, self.id, position_bits=31))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        with self.assertRaises(ValueError):
            list(native.stream_levels(self.server.address, self.id, mode="nothing"))



class NativeAttributes(unittest.TestCase):
    """Issue 26: colour through the C API into numpy, in both modes, bit for bit at every level."""

    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)
        positions = bumpy_sphere(POINTS)
        # 8-bit colour, a smooth function of position with a jitter so neighbours differ.
        jitter = (np.arange(POINTS) * 7919) % 9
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

    def test_colours_arrive_as_uint8_arrays_and_details_rebuild_them(self):
        points = list(native.stream_levels(self.server.address, self.id, mode="points",
                                           lossless=True, attributes=["positions", "colors"]))
        details = list(native.stream_levels(self.server.address, self.id, mode="details",
                                            attributes="all"))
        self.assertEqual([l.level for l in points], [0, 1, 2])
        for p, d in zip(points, details):
            self.assertEqual(list(p.attributes), ["color"])
            self.assertEqual(p.attributes["color"].dtype, np.uint8)
            self.assertEqual(p.attributes["color"].shape, (len(p.positions), 3))
            self.assertIsNone(p.normals)
            np.testing.assert_array_equal(d.attributes["color"], p.attributes["color"])
        np.testing.assert_array_equal(points[-1].attributes["color"], self.colour)
        # Without a selection, no channel; a channel the hierarchy lacks keeps its status.
        plain = next(native.stream_levels(self.server.address, self.id, mode="points"))
        self.assertEqual(plain.attributes, {})
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, self.id, attributes="positions,albedo"))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)


if __name__ == "__main__":
    unittest.main()
