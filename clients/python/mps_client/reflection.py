"""A small server-reflection client: what grpcurl does, for machines without grpcurl.

It asks the server for its services and their descriptors (grpc.reflection.v1alpha), builds
them into a private descriptor pool and calls unary methods with messages made from those
descriptors alone, so nothing of mps.v1 needs to be compiled in.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

from ._pb import reflection_pb2, reflection_pb2_grpc


class ReflectionClient:
    def __init__(self, channel: grpc.Channel, timeout: float = 30.0):
        self.channel = channel
        self.timeout = timeout
        self._stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        self._pool = descriptor_pool.DescriptorPool()
        self._factory = message_factory.MessageFactory(self._pool)
        self._files: Dict[str, descriptor_pb2.FileDescriptorProto] = {}

    def _ask(self, **request) -> reflection_pb2.ServerReflectionResponse:
        responses = self._stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(**request)]), timeout=self.timeout)
        response = next(iter(responses))
        if response.HasField("error_response"):
            e = response.error_response
            raise LookupError(f"reflection: {e.error_message} (code {e.error_code})")
        return response

    def list_services(self) -> List[str]:
        response = self._ask(list_services="")
        return [s.name for s in response.list_services_response.service]

    def _take(self, response: reflection_pb2.ServerReflectionResponse) -> None:
        for blob in response.file_descriptor_response.file_descriptor_proto:
            proto = descriptor_pb2.FileDescriptorProto.FromString(blob)
            self._files.setdefault(proto.name, proto)

    def _add(self, name: str) -> None:
        """Adds file `name` to the pool after its dependencies, asking for missing ones."""
        if self._pool_has(name):
            return
        if name not in self._files:
            self._take(self._ask(file_by_filename=name))
        proto = self._files[name]
        for dependency in proto.dependency:
            self._add(dependency)
        self._pool.Add(proto)

    def _pool_has(self, name: str) -> bool:
        try:
            self._pool.FindFileByName(name)
            return True
        except KeyError:
            return False

    def file_containing(self, symbol: str) -> str:
        """Name of the file declaring `symbol`, loaded with its dependencies."""
        response = self._ask(file_containing_symbol=symbol)
        self._take(response)
        first = descriptor_pb2.FileDescriptorProto.FromString(
            response.file_descriptor_response.file_descriptor_proto[0])
        self._add(first.name)
        return first.name

    def service(self, name: str):
        """The ServiceDescriptor of a fully qualified service name, e.g. "mps.v1.Mps"."""
        self.file_containing(name)
        return self._pool.FindServiceByName(name)

    def message_class(self, full_name: str):
        return self._factory.GetPrototype(self._pool.FindMessageTypeByName(full_name))

    def call_unary(self, service: str, method: str, request: Optional[dict] = None,
                   timeout: Optional[float] = None):
        """Calls service/method with a request given as a JSON-like dict (proto field names);
        returns the response message (a dynamic message of the reflected type)."""
        descriptor = self.service(service).FindMethodByName(method)
        if descriptor is None:
            raise LookupError(f"{service} has no method {method}")
        if descriptor.client_streaming or descriptor.server_streaming:
            raise ValueError(f"{service}/{method} is a streaming method")
        request_class = self._factory.GetPrototype(descriptor.input_type)
        response_class = self._factory.GetPrototype(descriptor.output_type)
        message = json_format.ParseDict(request or {}, request_class())
        call = self.channel.unary_unary(f"/{service}/{method}",
                                        request_serializer=request_class.SerializeToString,
                                        response_deserializer=response_class.FromString)
        return call(message, timeout=timeout or self.timeout)
