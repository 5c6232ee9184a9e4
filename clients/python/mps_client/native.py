"""Details mode from Python, through libmps_client (the C API of clients/c/include/mps_client.h).

Details mode sends the finer levels as detail tuples that only the paper's synthesis (mps_core)
turns into points. Instead of re-implementing it, this module loads the C library with ctypes:
levels arrive as numpy arrays, bit for bit what the C++ client synthesizes. Points mode works too.

The library is found from `library=`, else $MPS_CLIENT_LIBRARY, else the libmps_client that the
build which made this package built (its path is recorded in `_build_info.py` at build time, by
clients/python/CMakeLists.txt), else "libmps_client.so.2" on the loader's path (an installed
one). Where none loads, LibraryNotFound names what was tried, what to build and what to set.
"""

import ctypes
import os
from typing import Iterator, Optional, Sequence

import grpc
import numpy as np

from .client import Level, MpsError

API_VERSION = 2


class _Options(ctypes.Structure):
    _fields_ = [
        ("start_level", ctypes.c_uint32),
        ("target_level", ctypes.c_int32),
        ("mode", ctypes.c_int32),
        ("lossless", ctypes.c_int32),
        ("position_bits", ctypes.c_uint32),
        ("version", ctypes.c_uint64),
        ("timeout_seconds", ctypes.c_double),
        ("token", ctypes.c_char_p),
        ("ca_file", ctypes.c_char_p),
        ("band_factors", ctypes.POINTER(ctypes.c_double)),
        ("band_factor_count", ctypes.c_size_t),
        ("any_order", ctypes.c_int32),
    ]


class _Level(ctypes.Structure):
    _fields_ = [
        ("level", ctypes.c_uint32),
        ("version", ctypes.c_uint64),
        ("point_count", ctypes.c_uint64),
        ("positions", ctypes.POINTER(ctypes.c_double)),
        ("normals", ctypes.POINTER(ctypes.c_double)),
        ("payload_bytes", ctypes.c_uint64),
        ("client_synthesis_ms", ctypes.c_double),
    ]


class _Attribute(ctypes.Structure):
    _fields_ = [
        ("name", ctypes.c_char_p),
        ("type", ctypes.c_char_p),
        ("components", ctypes.c_uint32),
        ("values", ctypes.POINTER(ctypes.c_double)),
    ]


SONAME = "libmps_client.so.2"


class LibraryNotFound(OSError):
    """No libmps_client could be loaded; the message says what was tried and what to do."""


def _built_library() -> Optional[str]:
    """The path of the library built beside this package, recorded at build time, or None."""
    try:
        from . import _build_info
    except ImportError:  # a package copied without the build's record
        return None
    return _build_info.CLIENT_LIBRARY


def _candidates(library: Optional[str]) -> list:
    """(where it came from, path or name) in the order they are tried."""
    if library:
        return [("library=", library)]
    if os.environ.get("MPS_CLIENT_LIBRARY"):
        return [("$MPS_CLIENT_LIBRARY", os.environ["MPS_CLIENT_LIBRARY"])]
    out = []
    built = _built_library()
    if built:
        out.append(("the build that made this package", built))
    out.append(("the loader's path", SONAME))
    return out


def _open(library: Optional[str]) -> ctypes.CDLL:
    tried = []
    for origin, path in _candidates(library):
        try:
            return ctypes.CDLL(path)
        except OSError as e:
            tried.append(f"{path} ({origin}): {e}")
    raise LibraryNotFound(
        "libmps_client (the C API that mps_client.native loads) was not found; tried " +
        "; ".join(tried) + ". Build it with `cmake --build build --target mps_python` (which "
        "builds clients/c's mps_client_c too and records its path in this package), or install "
        "it with `cmake --install build --component mps_client` and run ldconfig, or point "
        "MPS_CLIENT_LIBRARY at a libmps_client.so.2")


def load(library: Optional[str] = None) -> ctypes.CDLL:
    """The C library, with its functions' signatures declared. Raises LibraryNotFound."""
    lib = _open(library)
    lib.mps_client_api_version.restype = ctypes.c_int
    if lib.mps_client_api_version() != API_VERSION:
        raise RuntimeError(f"libmps_client has API version {lib.mps_client_api_version()}, "
                           f"this module expects {API_VERSION}")
    lib.mps_stream_options_init.argtypes = [ctypes.POINTER(_Options)]
    lib.mps_stream_open.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.POINTER(_Options),
                                    ctypes.POINTER(ctypes.c_void_p)]
    lib.mps_stream_open.restype = ctypes.c_int
    lib.mps_stream_open_region.argtypes = [ctypes.c_char_p, ctypes.c_char_p,
                                           ctypes.POINTER(_Options),
                                           ctypes.POINTER(ctypes.c_double), ctypes.c_char_p,
                                           ctypes.POINTER(ctypes.c_void_p)]
    lib.mps_stream_open_region.restype = ctypes.c_int
    lib.mps_stream_next.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Level)]
    lib.mps_stream_next.restype = ctypes.c_int
    lib.mps_stream_status.argtypes = [ctypes.c_void_p]
    lib.mps_stream_status.restype = ctypes.c_int
    lib.mps_stream_error.argtypes = [ctypes.c_void_p]
    lib.mps_stream_error.restype = ctypes.c_char_p
    lib.mps_stream_close.argtypes = [ctypes.c_void_p]
    lib.mps_stream_open_with_attributes.argtypes = [
        ctypes.c_char_p, ctypes.c_char_p, ctypes.POINTER(_Options), ctypes.c_char_p,
        ctypes.POINTER(ctypes.c_void_p)]
    lib.mps_stream_open_with_attributes.restype = ctypes.c_int
    lib.mps_stream_attribute_count.argtypes = [ctypes.c_void_p]
    lib.mps_stream_attribute_count.restype = ctypes.c_size_t
    lib.mps_stream_attribute.argtypes = [ctypes.c_void_p, ctypes.c_size_t,
                                         ctypes.POINTER(_Attribute)]
    lib.mps_stream_attribute.restype = ctypes.c_int
    if hasattr(lib, "mps_decoder_open"):  # issue 25's decoder; a library before it lacks it
        lib.mps_decoder_open.argtypes = [ctypes.POINTER(ctypes.c_void_p)]
        lib.mps_decoder_open.restype = ctypes.c_int
        lib.mps_decoder_add.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                        ctypes.POINTER(_Level)]
        lib.mps_decoder_add.restype = ctypes.c_int
    return lib


def _attributes(lib, stream, n: int) -> dict:
    """The level's channels as (n, components) arrays in their storage type (exact: the
    library's doubles hold every value of every type)."""
    out = {}
    channel = _Attribute()
    for k in range(lib.mps_stream_attribute_count(stream)):
        if lib.mps_stream_attribute(stream, k, ctypes.byref(channel)) != 0:
            raise MpsError(grpc.StatusCode.INTERNAL, f"attribute {k} could not be read")
        m = channel.components
        values = (np.ctypeslib.as_array(channel.values, shape=(n, m)) if n > 0
                  else np.zeros((0, m)))
        out[channel.name.decode()] = values.astype(np.dtype(channel.type.decode()))
    return out


def _error(lib, stream) -> MpsError:
    code = lib.mps_stream_status(stream)
    message = lib.mps_stream_error(stream).decode("utf-8", "replace")
    status = next((s for s in grpc.StatusCode if s.value[0] == code), grpc.StatusCode.UNKNOWN)
    # The C API's message starts with the code's name; MpsError adds it again.
    prefix = status.name + ": "
    return MpsError(status, message[len(prefix):] if message.startswith(prefix) else message)


def stream_levels(address: str, id: str, mode: str = "details", lossless: bool = False,
                  position_bits: int = 14, version: int = 0, start: int = 0,
                  target: Optional[int] = None, band_factors: Sequence[float] = (),
                  token: Optional[str] = None, ca_file: Optional[str] = None,
                  timeout: float = 60, library: Optional[str] = None,
                  any_order: bool = False, attributes=None,
                  box: Optional[Sequence[float]] = None) -> Iterator[Level]:
    """Yields each level, coarse to fine (float64 arrays, copied out of the library's buffers).
    `attributes`: what travels beside positions (StreamLevelsRequest.attributes), a list or a
    comma-separated string of positions, normals, colors, a channel's name or "all"; each
    level's channels then come in Level.attributes. `box` (x0, y0, z0, x1, y1, z1): only the
    points inside it (see mps_stream_open_region; in details mode the finest level is
    synthesized from the box's closure, not with any_order). Raises MpsError with the
    stream's status code on failure."""
    if mode not in ("points", "details"):
        raise ValueError("mode must be 'points' or 'details'")
    lib = load(library)
    options = _Options()
    lib.mps_stream_options_init(ctypes.byref(options))
    options.start_level = start
    options.target_level = -1 if target is None else target
    options.mode = 1 if mode == "details" else 0
    options.lossless = int(lossless)
    options.position_bits = position_bits
    options.version = version
    options.timeout_seconds = timeout
    options.token = token.encode() if token else None
    options.ca_file = ca_file.encode() if ca_file else None
    factors = (ctypes.c_double * len(band_factors))(*band_factors)
    options.band_factors = factors if band_factors else None
    options.band_factor_count = len(band_factors)
    options.any_order = int(any_order)
    stream = ctypes.c_void_p()
    try:
        if attributes is not None and not isinstance(attributes, str):
            attributes = ",".join(attributes)
        names = attributes.encode() if attributes else None
        if box is not None:
            corners = [float(v) for v in box]
            if len(corners) != 6:
                raise ValueError("box takes 6 numbers x0, y0, z0, x1, y1, z1")
            opened = lib.mps_stream_open_region(address.encode(), id.encode(),
                                                ctypes.byref(options),
                                                (ctypes.c_double * 6)(*corners), names,
                                                ctypes.byref(stream))
        else:
            opened = lib.mps_stream_open_with_attributes(address.encode(), id.encode(),
                                                         ctypes.byref(options), names,
                                                         ctypes.byref(stream))
        if opened != 0:
            raise _error(lib, stream)
        level = _Level()
        while True:
            got = lib.mps_stream_next(stream, ctypes.byref(level))
            if got == 0:
                return
            if got < 0:
                raise _error(lib, stream)
            yield _copied(lib, stream, level)
    finally:
        lib.mps_stream_close(stream)


def _copied(lib, stream, level: _Level) -> Level:
    """The level the library handed out, copied into numpy arrays (its buffers are reused)."""
    n = level.point_count
    # A region's empty level has no arrays to point at (NULL).
    positions = (np.ctypeslib.as_array(level.positions, shape=(n, 3)).copy() if n > 0
                 else np.zeros((0, 3)))
    normals = (np.ctypeslib.as_array(level.normals, shape=(n, 3)).copy()
               if level.normals and n > 0 else None)
    return Level(level.version, level.level, positions, normals, _attributes(lib, stream, n),
                 level.payload_bytes)


class Decoder:
    """Turns the messages of a StreamLevels call that the caller makes itself (each a serialized
    mps.v1.StreamLevelsResponse) into levels, with the library's decoding and synthesis
    (mps_decoder_add): Draco and raw points, details synthesized with mps_core, a details
    region's cut to its box, and each version of a followed stream. Client.stream_levels uses it
    for details mode and quantized points, over its own channel. Raises LibraryNotFound without
    a library, or with one from before the decoder (API version 2 without mps_decoder_open)."""

    def __init__(self, library: Optional[str] = None):
        self._lib = load(library)
        if not hasattr(self._lib, "mps_decoder_open"):
            raise LibraryNotFound(f"{self._lib._name} has no mps_decoder_open (a libmps_client "
                                  "from before it): rebuild it with `cmake --build build "
                                  "--target mps_python`")
        self._stream = ctypes.c_void_p()
        if self._lib.mps_decoder_open(ctypes.byref(self._stream)) != 0:
            raise MemoryError("mps_decoder_open failed")
        self._level = _Level()

    def add(self, message: bytes) -> Optional[Level]:
        """The level `message` completed, or None. Raises MpsError (DATA_LOSS for a message
        that does not parse, comes out of order or does not decode)."""
        got = self._lib.mps_decoder_add(self._stream, message, len(message),
                                        ctypes.byref(self._level))
        if got < 0:
            raise _error(self._lib, self._stream)
        return _copied(self._lib, self._stream, self._level) if got == 1 else None

    def close(self) -> None:
        if self._stream:
            self._lib.mps_stream_close(self._stream)
            self._stream = ctypes.c_void_p()

    def __enter__(self) -> "Decoder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
