"""Python client of the mps.v1 service (multiresolution point-set surfaces over gRPC).

Uploads point sets, runs analyses, streams levels into numpy arrays and edits hierarchies. Needs
only python3-grpcio and python3-numpy; levels travel as raw little-endian floats, so no Draco is
needed. The stubs under mps_client._pb are generated at build time (see CMakeLists.txt).
Details mode, whose finer levels only mps_core synthesizes, goes through the C library
libmps_client with `mps_client.native` (ctypes).
"""

from ._pb import mps_pb2 as pb
from .client import Client, ErrorInfo, Level, MpsError, UploadResult
from . import native
from .reflection import ReflectionClient

__all__ = ["Client", "ErrorInfo", "Level", "MpsError", "UploadResult", "ReflectionClient",
           "native", "pb"]
