"""The mps.v1 client: upload, analyse, stream levels into numpy arrays, edit.

Every call has a deadline (the client's `timeout`, seconds, unless a call is given its own) and,
with a token, the metadata "authorization: Bearer TOKEN" that mps-server --tokens asks for;
errors raise MpsError, which keeps the gRPC status code. Every call that names a hierarchy
carries it as `mps-hierarchy` metadata, so that a router in front of several replicas (nginx,
`hash $http_mps_hierarchy consistent`) sends a model's calls to one replica.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Callable, Iterator, Optional, Sequence

import grpc
import numpy as np

from ._pb import health_pb2, health_pb2_grpc, mps_pb2, mps_pb2_grpc

#: Upload slice size: under the server's smallest message limit (--max-message-mb 1) with the
#: message's framing.
UPLOAD_CHUNK_BYTES = (1 << 20) - 4096

#: The call metadata naming the hierarchy a call is about (for routing to its replica).
HIERARCHY_HEADER = "mps-hierarchy"


def _routing(request) -> tuple:
    """The metadata of a call with `request`: its hierarchy id, when it names one."""
    id = getattr(request, "id", "")
    return ((HIERARCHY_HEADER, id),) if id else ()

_SCALING = {
    "none": mps_pb2.DETAIL_SCALING_NONE,
    "area": mps_pb2.DETAIL_SCALING_AREA,
    "length": mps_pb2.DETAIL_SCALING_LENGTH,
}
_VARIANT = {"exact": mps_pb2.SYNTHESIS_VARIANT_EXACT, "fast": mps_pb2.SYNTHESIS_VARIANT_FAST}
_RAW = {
    mps_pb2.LEVEL_ENCODING_RAW_FLOAT32: np.dtype("<f4"),
    mps_pb2.LEVEL_ENCODING_RAW_FLOAT64: np.dtype("<f8"),
}


@dataclasses.dataclass(frozen=True)
class ErrorInfo:
    """The server's mps.v1.ErrorInfo, with the reason by name.

    reason: the ErrorInfo.Reason enum's name ("HIERARCHY_NOT_FOUND", "VERSION_MISMATCH", ...);
    reason_code: its number (mps_pb2.ErrorInfo.HIERARCHY_NOT_FOUND ...), also for reasons newer
    than this client's stubs, whose name is then "REASON_<number>". The other fields as in
    mps.proto: id, current_version, limit (an mps-server option) and limit_value.
    """

    reason: str
    reason_code: int
    id: str = ""
    current_version: int = 0
    limit: str = ""
    limit_value: int = 0

    @classmethod
    def from_proto(cls, message: mps_pb2.ErrorInfo) -> "ErrorInfo":
        code = int(message.reason)
        try:
            name = mps_pb2.ErrorInfo.Reason.Name(code)
        except ValueError:  # a reason newer than these stubs
            name = f"REASON_{code}"
        return cls(name, code, message.id, message.current_version, message.limit,
                   message.limit_value)


class MpsError(Exception):
    """A failed call: `code` is the grpc.StatusCode, `details` the server's one-line reason,
    `info` the server's ErrorInfo (reason by name, reason_code, id, current_version, limit,
    limit_value) or None."""

    def __init__(self, code: grpc.StatusCode, details: str, info: Optional[ErrorInfo] = None):
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details
        self.info = info

    @classmethod
    def from_rpc(cls, error: grpc.RpcError) -> "MpsError":
        """Reads the ErrorInfo from the status details (a google.rpc.Status in the
        grpc-status-details-bin trailer)."""
        info = None
        for key, value in error.trailing_metadata() or ():
            if key == "grpc-status-details-bin":
                for detail in mps_pb2.RpcStatus.FromString(value).details:
                    candidate = mps_pb2.ErrorInfo()
                    if detail.Unpack(candidate):
                        info = ErrorInfo.from_proto(candidate)
        return cls(error.code(), error.details(), info)


@dataclasses.dataclass
class Level:
    """One level of one version: positions (n, 3) and normals (n, 3) or None, in level order;
    attributes: each channel the stream carried (native.stream_levels with `attributes`), by
    name, an (n, components) array in its storage type ("color": uint8 0..255 or float 0..1).
    payload_bytes: what the level took on the wire (a delta's bytes when it came as one)."""

    version: int
    level: int
    positions: np.ndarray
    normals: Optional[np.ndarray]
    attributes: dict = dataclasses.field(default_factory=dict)
    payload_bytes: int = 0


@dataclasses.dataclass
class UploadResult:
    id: str
    points: int
    has_normals: bool
    bytes_received: int


def _ply_bytes(positions: np.ndarray, normals: Optional[np.ndarray]) -> bytes:
    """A binary little-endian PLY of x y z (and nx ny nz), float32 when both arrays are float32
    and float64 otherwise: exact either way, and no Draco."""
    single = positions.dtype == np.float32 and (normals is None or normals.dtype == np.float32)
    kind, dtype = ("float", "<f4") if single else ("double", "<f8")
    columns = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    header = "ply\nformat binary_little_endian 1.0\n"
    header += f"element vertex {len(positions)}\n"
    header += "".join(f"property {kind} {c}\n" for c in columns)
    header += "end_header\n"
    table = positions if normals is None else np.hstack([positions, normals])
    return header.encode("ascii") + np.ascontiguousarray(table, dtype=dtype).tobytes()


def _points_array(values, name: str, keep_float32: bool = False) -> np.ndarray:
    """`values` as an (n, 3) float64 array; with keep_float32, a float32 array stays float32."""
    array = np.asarray(values)
    dtype = np.float32 if keep_float32 and array.dtype == np.float32 else np.float64
    array = array.astype(dtype, copy=False)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {array.shape}")
    return array


def _affine(transform) -> mps_pb2.AffineTransform:
    m = np.asarray(transform, dtype=np.float64)
    if m.shape != (3, 4):
        raise ValueError(f"transform must be 3x4 [A | t], got shape {m.shape}")
    rows = [mps_pb2.Vector3(x=r[0], y=r[1], z=r[2]) for r in m[:, :3]]
    t = m[:, 3]
    return mps_pb2.AffineTransform(row_x=rows[0], row_y=rows[1], row_z=rows[2],
                                   translation=mps_pb2.Vector3(x=t[0], y=t[1], z=t[2]))


#: Files the server parses itself, sent as their bytes.
_FILE_FORMATS = {".ply": mps_pb2.PAYLOAD_FORMAT_PLY, ".drc": mps_pb2.PAYLOAD_FORMAT_DRACO}


def _text_lines(data: bytes, format: str):
    """(line number, words) of each line with content, '#' comments stripped."""
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as e:
        raise ValueError(f"{format}: not an ASCII text file ({e.reason} at byte {e.start})")
    for number, line in enumerate(text.split("\n"), start=1):
        words = line.split("#", 1)[0].split()
        if words:
            yield number, words


def _numbers(words, format: str, number: int) -> list:
    try:
        return [float(w) for w in words]
    except ValueError:
        raise ValueError(f"{format}: line {number}: bad number in {' '.join(words)[:40]!r}")


def _read_obj(data: bytes):
    """OBJ `v` lines, and `vn` lines as normals when there is one for each vertex (as mps_core)."""
    positions, normals = [], []
    for number, words in _text_lines(data, "OBJ"):
        if words[0] not in ("v", "vn"):
            continue  # faces, vt, vp, groups: not ours
        if len(words) < 4:
            raise ValueError(f"OBJ: line {number}: expected three coordinates")
        (positions if words[0] == "v" else normals).append(_numbers(words[1:4], "OBJ", number))
    if not positions:
        raise ValueError("OBJ: no vertex ('v') line")
    return np.array(positions), (np.array(normals) if len(normals) == len(positions) else None)


def _read_off(data: bytes):
    """OFF, COFF, NOFF, CNOFF: the vertices (with normals for N), faces skipped."""
    lines = _text_lines(data, "OFF")
    number, words = next(lines, (0, None))
    if words is None:
        raise ValueError("OFF: the input has no header")
    keyword = words[0]
    prefix = keyword[:-3]
    if not keyword.endswith("OFF") or prefix.strip("CN"):
        raise ValueError(f"OFF: not an OFF file (the header is {keyword[:40]!r})")
    counts = words[1:] or next(lines, (0, []))[1]
    if len(counts) < 2 or not counts[0].isdigit():
        raise ValueError(f"OFF: line {number}: expected 'vertices faces [edges]'")
    columns = 6 if "N" in prefix else 3
    rows = []
    for _ in range(int(counts[0])):
        number, words = next(lines, (0, None))
        if words is None:
            raise ValueError(f"OFF: the file is truncated after {len(rows)} of {counts[0]} "
                             "vertices")
        if len(words) < columns:
            raise ValueError(f"OFF: line {number}: expected {columns} numbers")
        rows.append(_numbers(words[:columns], "OFF", number))
    table = np.array(rows).reshape(-1, columns)
    return table[:, :3], (table[:, 3:] if columns == 6 else None)


def _read_xyz(data: bytes):
    """XYZ: three columns (x y z) or six (x y z nx ny nz) on every line."""
    rows = []
    for number, words in _text_lines(data, "XYZ"):
        if len(words) not in (3, 6) or (rows and len(words) != len(rows[0])):
            raise ValueError(f"XYZ: line {number}: {len(words)} columns; expected 3 or 6, the "
                             "same on every line")
        rows.append(_numbers(words, "XYZ", number))
    if not rows:
        raise ValueError("XYZ: no point")
    table = np.array(rows)
    return table[:, :3], (table[:, 3:] if table.shape[1] == 6 else None)


#: Files parsed here (the server takes only PLY and Draco).
_TEXT_FORMATS = {".obj": _read_obj, ".off": _read_off, ".xyz": _read_xyz}


class Client:
    """A connection to an mps-server, e.g. Client("127.0.0.1:50051").

    token: sent as "authorization: Bearer TOKEN" on every call (default: $MPS_TOKEN, if set).
    ca: a PEM file of roots: TLS, verifying the server with them; tls=True: TLS with gRPC's
    default roots. cert and key: PEM files of a client certificate, for mutual TLS (implies TLS).
    """

    def __init__(self, target: str, timeout: float = 60.0, token: Optional[str] = None,
                 ca: Optional[str] = None, tls: bool = False, cert: Optional[str] = None,
                 key: Optional[str] = None):
        self.timeout = timeout
        if token is None:
            token = os.environ.get("MPS_TOKEN") or None
        if token is not None and not all(" " < c <= "~" for c in token):
            raise ValueError("the token must be printable ASCII without spaces")
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        if (cert is None) != (key is None):
            raise ValueError("cert and key go together")
        options = [("grpc.max_receive_message_length", 8 << 20)]
        if tls or ca is not None or cert is not None:

            def read(path):
                if path is None:
                    return None
                with open(path, "rb") as f:
                    return f.read()

            credentials = grpc.ssl_channel_credentials(
                root_certificates=read(ca), private_key=read(key),
                certificate_chain=read(cert))
            self.channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self.channel = grpc.insecure_channel(target, options=options)
        self.stub = mps_pb2_grpc.MpsStub(self.channel)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method, request, timeout: Optional[float] = None):
        try:
            return method(request, timeout=timeout or self.timeout,
                          metadata=self._metadata + _routing(request))
        except grpc.RpcError as e:
            raise MpsError.from_rpc(e) from None

    # --- health ----------------------------------------------------------------------------

    def health(self, service: str = "mps.v1.Mps") -> bool:
        """Whether the standard health service reports `service` ("" for the server) SERVING."""
        stub = health_pb2_grpc.HealthStub(self.channel)
        response = self._call(stub.Check, health_pb2.HealthCheckRequest(service=service))
        return response.status == health_pb2.HealthCheckResponse.SERVING

    # --- upload and analysis ---------------------------------------------------------------

    def upload(self, positions, normals=None, name: str = "") -> UploadResult:
        """Uploads points (n, 3) and optional normals (n, 3) as binary PLY; version 0. float32
        arrays travel as float32 (both arrays float32), anything else as float64: exact."""
        positions = _points_array(positions, "positions", keep_float32=True)
        if normals is not None:
            normals = _points_array(normals, "normals", keep_float32=True)
            if normals.shape != positions.shape:
                raise ValueError("normals must match positions")
        payload = _ply_bytes(positions, normals)
        chunks = (payload[start:start + UPLOAD_CHUNK_BYTES]
                  for start in range(0, len(payload), UPLOAD_CHUNK_BYTES))
        return self._upload(mps_pb2.UploadHeader(name=name, format=mps_pb2.PAYLOAD_FORMAT_PLY,
                                                 total_bytes=len(payload)), chunks)

    def upload_file(self, path, name: Optional[str] = None) -> UploadResult:
        """Uploads a point-set file, as `mps upload FILE --raw` does: a .ply (ascii or binary)
        or .drc (Draco) file goes as its bytes, read in slices, so the server parses exactly
        what is on disk (float32 stays float32); a .obj, .off or .xyz file is parsed here (the
        server takes only PLY and Draco) and goes as float64 PLY, exact for its decimal numbers.
        name: default the file's stem, as the CLI names it."""
        path = os.fspath(path)
        stem, ext = os.path.splitext(os.path.basename(path))
        ext = ext.lower()
        if name is None:
            name = stem
        if ext in _TEXT_FORMATS:
            with open(path, "rb") as f:
                positions, normals = _TEXT_FORMATS[ext](f.read())
            return self.upload(positions, normals, name=name)
        if ext not in _FILE_FORMATS:
            raise ValueError(f"'{path}': the extension must be one of .ply .drc .obj .off .xyz")
        total = os.path.getsize(path)

        def chunks():
            with open(path, "rb") as f:
                while chunk := f.read(UPLOAD_CHUNK_BYTES):
                    yield chunk

        return self._upload(mps_pb2.UploadHeader(name=name, format=_FILE_FORMATS[ext],
                                                 total_bytes=total), chunks())

    def _upload(self, header: mps_pb2.UploadHeader, chunks) -> UploadResult:
        def messages():
            yield mps_pb2.UploadRequest(header=header)
            for chunk in chunks:
                yield mps_pb2.UploadRequest(chunk=chunk)

        r = self._call(self.stub.Upload, messages())
        return UploadResult(r.id, r.points, r.has_normals, r.bytes_received)

    def analyze(self, id: str, levels: int = 0, min_level_points: int = 0, k: int = 0,
                coarsest_points: int = 0,
                scaling: str = "none", variant: str = "exact",
                progress: Optional[Callable[[mps_pb2.AnalyzeProgress], None]] = None,
                timeout: Optional[float] = None) -> mps_pb2.AnalysisSummary:
        """Analyses `id` into exactly `levels` levels, or down to `coarsest_points` (0 = the
        server's automatic depth); returns the summary."""
        options = mps_pb2.AnalysisOptions(levels=levels, coarsest_points=coarsest_points,
                                          min_level_points=min_level_points,
                                          mls_k=k, scaling=_SCALING[scaling],
                                          variant=_VARIANT[variant])
        summary = None
        try:
            for message in self.stub.Analyze(mps_pb2.AnalyzeRequest(id=id, options=options),
                                             timeout=timeout or self.timeout,
                                             metadata=self._metadata +
                                             ((HIERARCHY_HEADER, id),)):
                if message.HasField("progress") and progress is not None:
                    progress(message.progress)
                elif message.HasField("summary"):
                    summary = message.summary
        except grpc.RpcError as e:
            raise MpsError.from_rpc(e) from None
        if summary is None:
            raise MpsError(grpc.StatusCode.INTERNAL, "the analysis ended without a summary")
        return summary

    # --- reading ---------------------------------------------------------------------------

    def info(self, id: str, version: int = 0) -> mps_pb2.HierarchyInfo:
        """The hierarchy (version 0: the current one; else an older one still held)."""
        return self._call(self.stub.GetInfo, mps_pb2.GetInfoRequest(id=id, version=version))

    def list_page(self, page_size: int = 0, page_token: str = "") -> mps_pb2.ListResponse:
        """One page of List (page_size 0: the server's default)."""
        return self._call(self.stub.List,
                          mps_pb2.ListRequest(page_size=page_size, page_token=page_token))

    def list(self, page_size: int = 0) -> list:
        """Every hierarchy, in creation order, following the pages."""
        out, token = [], ""
        while True:
            page = self.list_page(page_size, token)
            out.extend(page.hierarchies)
            token = page.next_page_token
            if not token:
                return out

    def delete(self, id: str) -> None:
        self._call(self.stub.Delete, mps_pb2.DeleteRequest(id=id))

    def revert(self, id: str, to_version: int, expected_version: int = 0) -> int:
        """Makes a new version equal to `to_version` (undo); returns the new version."""
        return self._call(self.stub.Revert, mps_pb2.RevertRequest(
            id=id, to_version=to_version, expected_version=expected_version)).version

    def stream_levels(self, id: str, start: int = 0, target: Optional[int] = None,
                      dtype=np.float64, follow: bool = False, band_factors: Sequence[float] = (),
                      timeout: Optional[float] = None,
                      box: Optional[Sequence[float]] = None, mode: str = "points",
                      bits: Optional[int] = None, any_order: bool = False,
                      version: int = 0, attributes=None, deltas: bool = False,
                      library: Optional[str] = None) -> Iterator[Level]:
        """Yields levels start..target (default: the finest), coarse to fine, as they arrive.

        Points mode without `bits`: float64 asks for a lossless stream (RAW_FLOAT64: the
        server's values exactly), float32 for RAW_FLOAT32 (rounded to nearest), decoded here.
        mode="details" (the finer levels as detail tuples, synthesized into points by mps_core),
        `bits` (Quantization.position_bits: quantized, else lossless), `any_order`,
        `attributes` and `deltas` go through libmps_client's decoder (native.Decoder; `library`
        as native.load takes it) over this client's channel, and yield float64 arrays: bit for
        bit what the C API and `mps stream --mode details` make.

        follow: the stream goes on with the newest version after each one; versions created
        meanwhile are skipped (see mps.proto), in either mode. deltas (with follow): later
        versions' levels may come as the points that changed (accept_deltas: lossless or raw
        points mode, a box's part of each level included), applied by the decoder, so every
        level is still yielded whole; Level.payload_bytes says what it cost.
        box (x0, y0, z0, x1, y1, z1): only the points inside it (StreamLevelsRequest.region:
        the finest level exactly, coarser levels with a small margin; in details mode the
        finest level is synthesized from the box's closure and cut to the box; a follower gets
        only the versions that change something inside it).
        attributes (StreamLevelsRequest.attributes: a list or a comma-separated string of
        positions, normals, colors, a channel's name or "all"): into Level.attributes.
        version: 0 the current one, else an older one still held (with follow, the stream goes
        on with the current version after it). Closing the generator cancels the call.
        """
        if mode not in ("points", "details"):
            raise ValueError("mode must be 'points' or 'details'")
        dtype = np.dtype(dtype)
        if dtype not in (np.float64, np.float32):
            raise ValueError("dtype must be float64 or float32")
        if isinstance(attributes, str):
            attributes = [a for a in attributes.split(",") if a]
        if deltas and not follow:
            raise ValueError("deltas go with follow (the versions after the first)")
        decoded = (mode == "details" or bits is not None or any_order or bool(attributes) or
                   deltas)
        if decoded and dtype != np.float64:
            raise ValueError("dtype float32 is the RAW_FLOAT32 encoding of points mode; details "
                             "mode, bits, any_order, attributes and deltas give float64 arrays")
        request = mps_pb2.StreamLevelsRequest(
            id=id, start_level=start, follow=follow, band_factors=list(band_factors),
            any_order=any_order, version=version, attributes=list(attributes or ()),
            accept_deltas=deltas)
        if target is not None:
            request.target_level = target
        if box is not None:
            request.region.box.CopyFrom(_box(box))
        if decoded:
            return self._decoded_levels(request, mode, bits, timeout, library)
        return self._raw_levels(request, dtype, timeout)

    def _raw_levels(self, request, dtype: np.dtype, timeout) -> Iterator[Level]:
        """Points mode in raw floats, decoded here (no Draco, no mps_core)."""
        lossless = dtype == np.float64
        request.mode = mps_pb2.TRANSFER_MODE_POINTS
        request.quantization.CopyFrom(mps_pb2.Quantization(lossless=lossless))
        request.accepted_encodings.append(mps_pb2.LEVEL_ENCODING_RAW_FLOAT64 if lossless
                                          else mps_pb2.LEVEL_ENCODING_RAW_FLOAT32)
        call = self.stub.StreamLevels(request, timeout=timeout or self.timeout,
                                      metadata=self._metadata + _routing(request))
        try:
            yield from _assemble(call)
        except grpc.RpcError as e:
            raise MpsError.from_rpc(e) from None
        finally:
            call.cancel()

    def _decoded_levels(self, request, mode: str, bits: Optional[int], timeout,
                        library: Optional[str]) -> Iterator[Level]:
        """Details mode, or quantized points: the messages go to libmps_client's decoder as
        the bytes they came in (the default encodings, Draco and details, which it decodes)."""
        from .native import Decoder  # native imports this module; ctypes only when asked

        request.mode = (mps_pb2.TRANSFER_MODE_DETAILS if mode == "details"
                        else mps_pb2.TRANSFER_MODE_POINTS)
        request.quantization.lossless = bits is None
        if bits is not None:
            request.quantization.position_bits = bits
        decoder = Decoder(library)
        # No response deserializer: grpcio hands out each message's bytes, which the decoder
        # parses itself (no Python protobuf of every chunk).
        method = self.channel.unary_stream(
            "/mps.v1.Mps/StreamLevels",
            request_serializer=mps_pb2.StreamLevelsRequest.SerializeToString)
        call = method(request, timeout=timeout or self.timeout,
                      metadata=self._metadata + _routing(request))
        try:
            for message in call:
                level = decoder.add(message)
                if level is not None:
                    yield level
        except grpc.RpcError as e:
            raise MpsError.from_rpc(e) from None
        finally:
            call.cancel()
            decoder.close()

    def fetch_level(self, id: str, level: Optional[int] = None, dtype=np.float64) -> Level:
        """One level (default: the finest) of the current version."""
        if level is None:
            level = len(self.info(id).levels) - 1
            if level < 0:
                raise MpsError(grpc.StatusCode.FAILED_PRECONDITION, f"'{id}' is not analysed")
        for received in self.stream_levels(id, start=level, target=level, dtype=dtype):
            return received
        raise MpsError(grpc.StatusCode.INTERNAL, "the stream ended without the level")

    # --- editing ---------------------------------------------------------------------------

    def deform(self, id: str, level: int, transform, expected_version: int = 0,
               center=None, radius: Optional[float] = None) -> mps_pb2.EditResponse:
        """x' = A x + t on a level (transform: 3x4 [A | t]); with center and radius, inside a
        sphere with smooth fall-off. A stale expected_version raises ABORTED."""
        request = mps_pb2.EditRequest(id=id, expected_version=expected_version)
        if center is not None or radius is not None:
            c = np.asarray(center, dtype=np.float64)
            request.region.level = level
            request.region.transform.CopyFrom(_affine(transform))
            request.region.center.CopyFrom(mps_pb2.Vector3(x=c[0], y=c[1], z=c[2]))
            request.region.radius = float(radius)
        else:
            request.affine.level = level
            request.affine.transform.CopyFrom(_affine(transform))
        return self._call(self.stub.Edit, request)

    def set_positions(self, id: str, level: int, indices, positions,
                      expected_version: int = 0) -> mps_pb2.EditResponse:
        """New positions (k, 3) for the listed points of a level."""
        positions = _points_array(positions, "positions")
        request = mps_pb2.EditRequest(id=id, expected_version=expected_version)
        request.positions.level = level
        request.positions.indices.extend(int(i) for i in indices)
        request.positions.positions.extend(positions.ravel().tolist())
        return self._call(self.stub.Edit, request)

    def scale_bands(self, id: str, factors: Sequence[float],
                    expected_version: int = 0) -> mps_pb2.EditResponse:
        """Commits band-scaling factors (factors[i] scales the details that build level i+1)."""
        request = mps_pb2.EditRequest(id=id, expected_version=expected_version)
        request.band_scaling.factors.extend(float(f) for f in factors)
        return self._call(self.stub.Edit, request)


def _box(box) -> "mps_pb2.BoundingBox":
    """(x0, y0, z0, x1, y1, z1) as a BoundingBox (the server checks the numbers)."""
    b = [float(v) for v in box]
    if len(b) != 6:
        raise ValueError("box takes 6 numbers x0, y0, z0, x1, y1, z1")
    return mps_pb2.BoundingBox(min=mps_pb2.Vector3(x=b[0], y=b[1], z=b[2]),
                               max=mps_pb2.Vector3(x=b[3], y=b[4], z=b[5]))


def _assemble(messages) -> Iterator[Level]:
    """Reassembles each level's chunks and decodes raw payloads into arrays."""
    version, pending, level = None, [], None
    for m in messages:
        kind = m.WhichOneof("kind")
        if kind == "header":
            if pending:
                raise MpsError(grpc.StatusCode.DATA_LOSS, "header in the middle of a level")
            version = m.version
            continue
        if kind != "chunk" or version is None or m.version != version:
            raise MpsError(grpc.StatusCode.DATA_LOSS, "level data out of order")
        chunk = m.chunk
        if chunk.chunk_index == 0:
            pending, level = [], chunk.level
        elif chunk.level != level or chunk.chunk_index != len(pending):
            raise MpsError(grpc.StatusCode.DATA_LOSS, "chunk out of order")
        pending.append(chunk.data)
        if len(pending) < chunk.chunk_count:
            continue
        payload = b"".join(pending)
        pending = []
        if chunk.encoding not in _RAW:
            raise MpsError(grpc.StatusCode.DATA_LOSS,
                           f"level {chunk.level}: encoding {chunk.encoding} is not raw")
        dtype, n = _RAW[chunk.encoding], chunk.point_count
        block = 3 * n
        expected = block * dtype.itemsize * (2 if chunk.has_normals else 1)
        if len(payload) != expected or len(payload) != chunk.payload_bytes:
            raise MpsError(grpc.StatusCode.DATA_LOSS,
                           f"level {chunk.level}: {len(payload)} bytes, expected {expected}")
        numbers = np.frombuffer(payload, dtype=dtype)
        positions = numbers[:block].reshape(n, 3).astype(dtype.newbyteorder("="))
        normals = (numbers[block:].reshape(n, 3).astype(dtype.newbyteorder("="))
                   if chunk.has_normals else None)
        yield Level(version, chunk.level, positions, normals, payload_bytes=len(payload))
