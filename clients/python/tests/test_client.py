"""mps_client against a real mps-server: upload, analysis, levels as numpy arrays, edits."""

import os
import tempfile
import unittest

import grpc
import numpy as np

from mps_client import Client, MpsError, pb
from server_process import ServerProcess, bumpy_sphere, make_pki

POINTS = 3000


def normalized_rms(a: np.ndarray, b: np.ndarray, reference: np.ndarray) -> float:
    side = float(np.max(reference.max(axis=0) - reference.min(axis=0)))
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1)))) / side


class ClientAgainstServer(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)
        cls.input = bumpy_sphere(POINTS)
        up = cls.client.upload(cls.input, name="sphere")
        cls.id = up.id
        assert up.points == POINTS and not up.has_normals, up
        cls.summary = cls.client.analyze(cls.id, levels=3)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        assert cls.server.stop() == 0, "the server did not stop cleanly"

    def test_health_answers_for_mps_v1(self):
        self.assertTrue(self.client.health("mps.v1.Mps"))
        self.assertTrue(self.client.health(""))
        with self.assertRaises(MpsError) as e:
            self.client.health("mps.v1.Nothing")
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)

    def test_analysis_summary(self):
        s = self.summary
        self.assertEqual(s.id, self.id)
        self.assertEqual(s.version, 1)
        self.assertGreaterEqual(len(s.levels), 3)
        self.assertEqual(s.levels[-1].points, POINTS)
        points = [level.points for level in s.levels]
        self.assertEqual(points, sorted(points), "level 0 is the coarsest")
        self.assertGreater(s.total_duration.ToTimedelta().total_seconds(), 0)

    def test_levels_stream_coarse_to_fine_and_the_finest_reconstructs_the_input(self):
        info = self.client.info(self.id)
        levels = list(self.client.stream_levels(self.id))
        self.assertEqual([l.level for l in levels], list(range(len(info.levels))))
        for received, summary in zip(levels, info.levels):
            self.assertEqual(received.version, 1)
            self.assertEqual(received.positions.shape, (summary.points, 3))
            self.assertEqual(received.positions.dtype, np.float64)
            self.assertEqual(received.normals.shape, received.positions.shape)
            np.testing.assert_allclose(np.linalg.norm(received.normals, axis=1), 1, atol=1e-9)
        # The finest level is the reconstruction of the input, point for point (the paper's
        # exact synthesis; the C++ tests hold it to the same 1e-6 of the bounding box).
        self.assertLessEqual(normalized_rms(levels[-1].positions, self.input, self.input), 1e-6)

    def test_float32_is_the_float64_level_rounded(self):
        exact = self.client.fetch_level(self.id, 1)
        rounded = self.client.fetch_level(self.id, 1, dtype=np.float32)
        self.assertEqual(rounded.positions.dtype, np.float32)
        np.testing.assert_array_equal(rounded.positions, exact.positions.astype(np.float32))
        np.testing.assert_array_equal(rounded.normals, exact.normals.astype(np.float32))

    def test_errors_keep_their_status_codes(self):
        with self.assertRaises(MpsError) as e:
            self.client.info("h999")
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
        self.assertEqual(e.exception.info.reason, pb.ErrorInfo.HIERARCHY_NOT_FOUND)
        self.assertEqual(e.exception.info.id, "h999")
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels(self.id, start=42))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        self.assertEqual(e.exception.info.reason, pb.ErrorInfo.INVALID_REQUEST)

    def test_limits_name_their_option(self):
        limited = ServerProcess("--max-hierarchies", "1")
        try:
            with Client(limited.address) as client:
                client.upload(self.input[:100])
                with self.assertRaises(MpsError) as e:
                    client.upload(self.input[:100])
        finally:
            self.assertEqual(limited.stop(), 0)
        self.assertEqual(e.exception.code, grpc.StatusCode.RESOURCE_EXHAUSTED)
        self.assertEqual(e.exception.info.reason, pb.ErrorInfo.LIMIT_EXCEEDED)
        self.assertEqual(e.exception.info.limit, "max-hierarchies")
        self.assertEqual(e.exception.info.limit_value, 1)


class Editing(unittest.TestCase):
    """Each test on its own hierarchy, so that versions are known."""

    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)
        cls.input = bumpy_sphere(POINTS)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        assert cls.server.stop() == 0, "the server did not stop cleanly"

    def analysed(self) -> str:
        id = self.client.upload(self.input).id
        self.client.analyze(id, levels=3)
        return id

    def test_rigid_edit_of_the_coarsest_level_moves_the_finest_and_stale_versions_abort(self):
        id = self.analysed()
        c, s = np.cos(0.4), np.sin(0.4)
        m = np.array([[c, -s, 0, 0.3], [s, c, 0, -1.0], [0, 0, 1, 0.5]])
        edit = self.client.deform(id, 0, m, expected_version=1)
        self.assertEqual(edit.version, 2)
        finest = self.client.fetch_level(id)
        self.assertEqual(finest.version, 2)
        moved = self.input @ m[:, :3].T + m[:, 3]
        self.assertLessEqual(normalized_rms(finest.positions, moved, self.input), 1e-6)
        # Test-and-set: a stale version is ABORTED and changes nothing.
        with self.assertRaises(MpsError) as e:
            self.client.deform(id, 0, m, expected_version=1)
        self.assertEqual(e.exception.code, grpc.StatusCode.ABORTED)
        self.assertIn("current version is 2", e.exception.details)
        # ... with the structured cause in the status details.
        info = e.exception.info
        self.assertEqual(info.reason, pb.ErrorInfo.VERSION_MISMATCH)
        self.assertEqual(info.id, id)
        self.assertEqual(info.current_version, 2)
        self.assertEqual(self.client.info(id).version, 2)

    def test_positions_region_and_band_scaling_each_make_a_version(self):
        id = self.analysed()
        coarse = self.client.fetch_level(id, 0)
        target = coarse.positions[:2] + [0.0, 0.0, 0.05]
        self.assertEqual(self.client.set_positions(id, 0, [0, 1], target).version, 2)
        np.testing.assert_array_equal(self.client.fetch_level(id, 0).positions[:2], target)
        shift = np.hstack([np.eye(3), [[0.1], [0], [0]]])
        region = self.client.deform(id, 0, shift, center=[0, 0, 1], radius=0.5)
        self.assertEqual(region.version, 3)
        self.assertGreater(region.points_moved, 0)
        self.assertLess(region.points_moved, len(coarse.positions))
        self.assertEqual(self.client.scale_bands(id, [1, 2]).version, 4)
        self.assertEqual(list(self.client.info(id).band_factors)[:2], [1, 2])
        # Undo the scaling: version 5 is version 3 again.
        self.assertEqual(self.client.revert(id, 3), 5)
        self.assertEqual(list(self.client.info(id).band_factors), [])
        self.assertEqual(self.client.info(id, version=4).version, 4)
        self.assertEqual(self.client.info(id).oldest_version, 1)

    def test_a_follower_gets_the_next_version(self):
        id = self.analysed()
        levels = len(self.client.info(id).levels)
        stream = self.client.stream_levels(id, start=levels - 1, follow=True)
        first = next(stream)
        self.assertEqual(first.version, 1)
        self.client.deform(id, 0, np.hstack([np.eye(3), [[2], [0], [0]]]))
        second = next(stream)
        stream.close()  # cancels the call
        self.assertEqual(second.version, 2)
        moved = first.positions + [2, 0, 0]
        self.assertLessEqual(normalized_rms(second.positions, moved, first.positions), 1e-6)

    def test_uploaded_normals_are_kept(self):
        normals = self.input / np.linalg.norm(self.input, axis=1)[:, None]
        up = self.client.upload(self.input, normals, name="with normals")
        self.assertTrue(up.has_normals)
        info = self.client.info(up.id)
        self.assertTrue(info.input_has_normals)
        np.testing.assert_array_equal(
            [info.bounding_box.min.x, info.bounding_box.min.y, info.bounding_box.min.z],
            self.input.min(axis=0))
        self.client.delete(up.id)

    def test_list_follows_its_pages_in_creation_order(self):
        ids = [self.client.upload(self.input[:200], name=f"n{i}").id for i in range(5)]
        page = self.client.list_page(page_size=2)
        self.assertEqual(len(page.hierarchies), 2)
        self.assertTrue(page.next_page_token)
        listed = [h.id for h in self.client.list(page_size=2)]
        self.assertEqual([i for i in listed if i in ids], ids)
        for i in ids:
            self.client.delete(i)
        self.assertFalse(set(ids) & {h.id for h in self.client.list()})
        with self.assertRaises(MpsError) as e:
            self.client.list_page(page_token="not-a-token")
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)


class WithTokensAndTls(unittest.TestCase):
    """Against mps-server --tokens over TLS: the token travels on every call, the role and the
    tenant hold, health needs no token."""

    EDITOR, READER, OTHER = "py-editor-token-0001", "py-reader-token-0002", "py-other-token-0003"

    @classmethod
    def setUpClass(cls):
        cls.folder = tempfile.TemporaryDirectory()
        try:
            cls.pki = make_pki(cls.folder.name)
        except FileNotFoundError:
            raise unittest.SkipTest("openssl is not installed")
        tokens = os.path.join(cls.folder.name, "tokens")
        with open(tokens, "w") as f:
            f.write(f"# tenant py\n{cls.EDITOR} py editor\n{cls.READER} py reader\n"
                    f"{cls.OTHER} other editor\n")
        os.chmod(tokens, 0o600)
        cls.server = ServerProcess("--tokens", tokens, "--tls-cert", cls.pki["server.pem"],
                                   "--tls-key", cls.pki["server.key"])

    @classmethod
    def tearDownClass(cls):
        assert cls.server.stop() == 0, "the server did not stop cleanly"
        cls.folder.cleanup()

    def client(self, token=None) -> Client:
        return Client(self.server.address, timeout=60, token=token, ca=self.pki["ca.pem"])

    def test_tokens_roles_and_tenants(self):
        points = bumpy_sphere(500)
        with self.client(self.EDITOR) as editor, self.client(self.READER) as reader, \
                self.client(self.OTHER) as other, self.client() as anonymous:
            id = editor.upload(points, name="mine").id
            editor.analyze(id, levels=2, min_level_points=50)
            self.assertEqual([h.id for h in reader.list()], [id])
            self.assertEqual(len(list(reader.stream_levels(id))), len(reader.info(id).levels))
            with self.assertRaises(MpsError) as e:
                reader.upload(points)
            self.assertEqual(e.exception.code, grpc.StatusCode.PERMISSION_DENIED)
            self.assertEqual(e.exception.info.reason, pb.ErrorInfo.ROLE_NOT_PERMITTED)
            with self.assertRaises(MpsError) as e:
                anonymous.list()
            self.assertEqual(e.exception.code, grpc.StatusCode.UNAUTHENTICATED)
            self.assertEqual(e.exception.info.reason, pb.ErrorInfo.AUTHENTICATION_REQUIRED)
            self.assertTrue(anonymous.health())
            # Another tenant neither lists nor reaches it.
            self.assertEqual(other.list(), [])
            with self.assertRaises(MpsError) as e:
                other.info(id)
            self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
        # Without the CA, TLS does not verify.
        with Client(self.server.address, timeout=5, token=self.EDITOR, tls=True) as untrusting:
            with self.assertRaises(MpsError) as e:
                untrusting.list()
            self.assertEqual(e.exception.code, grpc.StatusCode.UNAVAILABLE)


if __name__ == "__main__":
    unittest.main()
