"""Details mode from Python through libmps_client (ctypes), against a real mps-server."""

import os
import unittest

import grpc
import numpy as np

from mps_client import Client, MpsError, native
from server_process import ServerProcess, bumpy_sphere

POINTS = 3000


@unittest.skipUnless(os.environ.get("MPS_CLIENT_LIBRARY"), "MPS_CLIENT_LIBRARY is not set")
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

    def test_errors_keep_their_status_codes(self):
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, "h999", mode="details"))
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
        with self.assertRaises(MpsError) as e:
            list(native.stream_levels(self.server.address, self.id, position_bits=31))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        with self.assertRaises(ValueError):
            list(native.stream_levels(self.server.address, self.id, mode="nothing"))


if __name__ == "__main__":
    unittest.main()
