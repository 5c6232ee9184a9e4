"""Server reflection, as grpcurl would use it: the services, their descriptors, and a call made
from reflected descriptors only."""

import unittest

import grpc

from mps_client import Client, ReflectionClient
from server_process import ServerProcess, bumpy_sphere


class Reflection(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = ServerProcess()
        cls.channel = grpc.insecure_channel(cls.server.address)
        cls.reflection = ReflectionClient(cls.channel)

    @classmethod
    def tearDownClass(cls):
        cls.channel.close()
        assert cls.server.stop() == 0

    def test_lists_the_services(self):
        services = self.reflection.list_services()
        for name in ("mps.v1.Mps", "grpc.health.v1.Health",
                     "grpc.reflection.v1alpha.ServerReflection"):
            self.assertIn(name, services)

    def test_describes_mps_v1_with_its_dependencies(self):
        service = self.reflection.service("mps.v1.Mps")
        self.assertEqual(service.file.name, "mps/v1/mps.proto")
        self.assertEqual(
            sorted(m.name for m in service.methods),
            sorted(["Upload", "Analyze", "StreamLevels", "Edit", "GetInfo", "List", "Delete",
                    "Revert", "ExportLevel", "AddPoints", "ErasePoints"]))
        stream = service.methods_by_name["StreamLevels"]
        self.assertTrue(stream.server_streaming)
        self.assertFalse(stream.client_streaming)
        # Well-known types come along as dependencies.
        summary = self.reflection.message_class("mps.v1.AnalysisSummary").DESCRIPTOR
        self.assertEqual(summary.fields_by_name["total_duration"].message_type.full_name,
                         "google.protobuf.Duration")
        mode = self.reflection._pool.FindEnumTypeByName("mps.v1.TransferMode")
        self.assertEqual(mode.values_by_number[0].name, "TRANSFER_MODE_UNSPECIFIED")

    def test_calls_list_and_get_info_from_reflected_descriptors(self):
        with Client(self.server.address) as client:
            id = client.upload(bumpy_sphere(500), name="reflected").id
        listed = self.reflection.call_unary("mps.v1.Mps", "List", {"page_size": 10})
        self.assertIn(id, [h.id for h in listed.hierarchies])
        info = self.reflection.call_unary("mps.v1.Mps", "GetInfo", {"id": id})
        self.assertEqual(info.name, "reflected")
        self.assertEqual(info.input_points, 500)
        self.assertEqual(info.version, 0)
        self.assertLess(info.bounding_box.min.x, info.bounding_box.max.x)
        with self.assertRaises(grpc.RpcError) as e:
            self.reflection.call_unary("mps.v1.Mps", "GetInfo", {"id": "h999"})
        self.assertEqual(e.exception.code(), grpc.StatusCode.NOT_FOUND)


if __name__ == "__main__":
    unittest.main()
