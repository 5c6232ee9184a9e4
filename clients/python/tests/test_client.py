"""mps_client against a real mps-server: upload, analysis, levels as numpy arrays, edits."""

import os
import shutil
import subprocess
import tempfile
import unittest

import grpc
import numpy as np

from mps_client import Client, ErrorInfo, MpsError, pb
from mps_client.client import _ply_bytes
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

    def test_a_box_streams_the_points_inside_it(self):
        levels = list(self.client.stream_levels(self.id))
        box = (-2, -0.25, -2, 2, 0.4, 0.1)
        region = list(self.client.stream_levels(self.id, box=box))
        self.assertEqual(len(region), len(levels))
        finest = levels[-1].positions
        inside = np.all((finest >= box[:3]) & (finest <= box[3:]), axis=1)
        np.testing.assert_array_equal(region[-1].positions, finest[inside])
        np.testing.assert_array_equal(region[-1].normals, levels[-1].normals[inside])
        self.assertEqual([len(l.positions) for l in
                          self.client.stream_levels(self.id, box=(5, 5, 5, 6, 6, 6))],
                         [0] * len(levels))
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels(self.id, box=(0, 0, float("nan"), 1, 1, 1)))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        with self.assertRaises(ValueError):
            list(self.client.stream_levels(self.id, box=(0, 0, 0)))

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
        self.assertEqual(e.exception.info.reason, "HIERARCHY_NOT_FOUND")
        self.assertEqual(e.exception.info.reason_code, pb.ErrorInfo.HIERARCHY_NOT_FOUND)
        self.assertEqual(e.exception.info.id, "h999")
        with self.assertRaises(MpsError) as e:
            list(self.client.stream_levels(self.id, start=42))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        self.assertEqual(e.exception.info.reason, "INVALID_REQUEST")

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
        self.assertEqual(e.exception.info.reason, "LIMIT_EXCEEDED")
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
        self.assertEqual(info.reason, "VERSION_MISMATCH")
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


def bounding_box(info) -> np.ndarray:
    box = info.bounding_box
    return np.array([[box.min.x, box.min.y, box.min.z], [box.max.x, box.max.y, box.max.z]])


class Uploads(unittest.TestCase):
    """Arrays keep their precision; files go as the server reads them (PLY, Draco) or are parsed
    here (OBJ, OFF, XYZ). The input's bounding box in GetInfo shows the values the server got."""

    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.client = Client(cls.server.address, timeout=60)
        cls.folder = tempfile.TemporaryDirectory()
        cls.points = bumpy_sphere(500)
        cls.normals = cls.points / np.linalg.norm(cls.points, axis=1)[:, None]

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.folder.cleanup()
        assert cls.server.stop() == 0, "the server did not stop cleanly"

    def path(self, name: str) -> str:
        return os.path.join(self.folder.name, name)

    def assert_received(self, up, positions, has_normals: bool):
        self.assertEqual(up.points, len(positions))
        self.assertEqual(up.has_normals, has_normals)
        expected = np.array([positions.min(axis=0), positions.max(axis=0)], dtype=np.float64)
        np.testing.assert_array_equal(bounding_box(self.client.info(up.id)), expected)

    def test_float32_arrays_travel_as_float32_and_others_as_float64(self):
        single = self.points.astype(np.float32)
        up = self.client.upload(single, self.normals.astype(np.float32))
        # 24 bytes a point: six float32 (float64 would be 48), plus the PLY header.
        self.assertLess(up.bytes_received, 500 * 24 + 200)
        self.assertGreaterEqual(up.bytes_received, 500 * 24)
        self.assert_received(up, single, True)
        up = self.client.upload(self.points)
        self.assertGreaterEqual(up.bytes_received, 500 * 24)  # three float64
        self.assert_received(up, self.points, False)
        # float32 positions with float64 normals: both as float64, nothing rounded.
        up = self.client.upload(single, self.normals)
        self.assertGreaterEqual(up.bytes_received, 500 * 48)
        self.assert_received(up, single, True)

    def test_a_ply_file_goes_as_its_bytes_named_after_the_file(self):
        path = self.path("Sphere.PLY")
        with open(path, "wb") as f:
            header = ("ply\nformat ascii 1.0\nelement vertex 500\nproperty float x\n"
                      "property float y\nproperty float z\nend_header\n")
            f.write(header.encode() + "".join(
                "%r %r %r\n" % tuple(map(float, p)) for p in self.points.astype(np.float32)
            ).encode())
        up = self.client.upload_file(path)
        self.assertEqual(up.bytes_received, os.path.getsize(path))
        self.assert_received(up, self.points.astype(np.float32), False)
        self.assertEqual([h.name for h in self.client.list() if h.id == up.id], ["Sphere"])
        up = self.client.upload_file(path, name="renamed")
        self.assertEqual([h.name for h in self.client.list() if h.id == up.id], ["renamed"])

    def test_a_draco_file_goes_as_its_bytes(self):
        encoder = shutil.which("draco_encoder")
        if encoder is None:
            self.skipTest("draco_encoder (Debian's draco) is not installed")
        ply, drc = self.path("for-draco.ply"), self.path("sphere.drc")
        with open(ply, "wb") as f:
            f.write(_ply_bytes(self.points.astype(np.float32), None))
        subprocess.run([encoder, "-point_cloud", "-i", ply, "-o", drc, "-qp", "0"],
                       check=True, capture_output=True)
        up = self.client.upload_file(drc)
        self.assertEqual(up.bytes_received, os.path.getsize(drc))
        self.assert_received(up, self.points.astype(np.float32), False)

    def test_obj_off_and_xyz_files_are_parsed_here(self):
        rows = lambda table: "".join(" ".join(repr(float(v)) for v in row) + "\n"
                                     for row in table)
        obj = "# OBJ\n" + "".join("v " + line for line in rows(self.points).splitlines(True))
        obj += "".join("vn " + line for line in rows(self.normals).splitlines(True))
        obj += "f 1 2 3\n"
        off = "NOFF\n# comment\n500 1 0\n" + rows(np.hstack([self.points, self.normals]))
        off += "3 0 1 2\n"
        xyz = rows(self.points)
        for name, text, has_normals in (("sphere.obj", obj, True), ("sphere.off", off, True),
                                        ("sphere.xyz", xyz, False)):
            with self.subTest(name):
                with open(self.path(name), "w") as f:
                    f.write(text)
                up = self.client.upload_file(self.path(name))
                self.assert_received(up, self.points, has_normals)

    def test_bad_files_raise_before_anything_is_sent(self):
        path = self.path("bad.xyz")
        with open(path, "w") as f:
            f.write("0 0 0\n1 1\n")
        with self.assertRaisesRegex(ValueError, "XYZ: line 2"):
            self.client.upload_file(path)
        with open(self.path("bad.off"), "w") as f:
            f.write("OFF\n3 0 0\n0 0 0\n")
        with self.assertRaisesRegex(ValueError, "truncated after 1 of 3"):
            self.client.upload_file(self.path("bad.off"))
        with self.assertRaisesRegex(ValueError, "extension"):
            self.client.upload_file(self.path("points.txt"))
        with self.assertRaises(FileNotFoundError):
            self.client.upload_file(self.path("absent.ply"))

    def test_the_server_refuses_a_malformed_ply_with_a_named_reason(self):
        path = self.path("broken.ply")
        with open(path, "wb") as f:
            f.write(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
        with self.assertRaises(MpsError) as e:
            self.client.upload_file(path)
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        self.assertEqual(e.exception.info.reason, "INVALID_REQUEST")


class ErrorInfoNames(unittest.TestCase):
    def test_a_reason_is_named_and_keeps_its_number(self):
        info = ErrorInfo.from_proto(pb.ErrorInfo(reason=pb.ErrorInfo.LIMIT_EXCEEDED,
                                                 limit="max-streams", limit_value=4))
        self.assertEqual((info.reason, info.reason_code), ("LIMIT_EXCEEDED", 7))
        self.assertEqual((info.limit, info.limit_value), ("max-streams", 4))

    def test_a_reason_newer_than_the_stubs_keeps_its_number_in_the_name(self):
        info = ErrorInfo.from_proto(pb.ErrorInfo(reason=99))
        self.assertEqual((info.reason, info.reason_code), ("REASON_99", 99))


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
            self.assertEqual(e.exception.info.reason, "ROLE_NOT_PERMITTED")
            with self.assertRaises(MpsError) as e:
                anonymous.list()
            self.assertEqual(e.exception.code, grpc.StatusCode.UNAUTHENTICATED)
            self.assertEqual(e.exception.info.reason, "AUTHENTICATION_REQUIRED")
            self.assertTrue(anonymous.health())
            # Another tenant neither lists nor reaches it.
            self.assertEqual(other.list(), [])
            with self.assertRaises(MpsError) as e:
                other.info(id)
            self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
            # Details mode goes over the same channel, with its TLS and its token (issue 25).
            details = list(reader.stream_levels(id, mode="details"))
            self.assertEqual(len(details), len(reader.info(id).levels))
            np.testing.assert_array_equal(details[-1].positions, reader.fetch_level(id).positions)
            with self.assertRaises(MpsError) as e:
                list(anonymous.stream_levels(id, mode="details"))
            self.assertEqual(e.exception.code, grpc.StatusCode.UNAUTHENTICATED)
        # Without the CA, TLS does not verify.
        with Client(self.server.address, timeout=5, token=self.EDITOR, tls=True) as untrusting:
            with self.assertRaises(MpsError) as e:
                untrusting.list()
            self.assertEqual(e.exception.code, grpc.StatusCode.UNAVAILABLE)


if __name__ == "__main__":
    unittest.main()
