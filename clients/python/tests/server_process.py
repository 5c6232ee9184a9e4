"""Starts mps-server ($MPS_SERVER_BIN) on a free loopback port, as the C++ e2e tests do."""

import os
import shutil
import signal
import subprocess

import numpy as np


class ServerProcess:
    def __init__(self, *extra: str):
        binary = os.environ.get("MPS_SERVER_BIN")
        if not binary:
            raise RuntimeError("set MPS_SERVER_BIN to the mps-server binary")
        # A throwaway server: in memory, never the user's default data directory.
        if not any(a.startswith(("--store", "--data-dir")) for a in extra):
            extra = (*extra, "--store", "memory")
        self.process = subprocess.Popen([binary, "--listen", "127.0.0.1:0", *extra],
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        line = self.process.stdout.readline().decode().strip()
        prefix = "listening on "
        if not line.startswith(prefix):
            self.process.kill()
            raise RuntimeError(f"mps-server said {line!r}: {self.process.stderr.read()!r}")
        self.address = line[len(prefix):]

    def stop(self) -> int:
        """SIGTERM, then the exit status."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()
        finally:
            self.process.stdout.close()
            self.process.stderr.close()


def bumpy_sphere(n: int) -> np.ndarray:
    """n points on a unit sphere with smooth bumps (Fibonacci spiral: deterministic)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    unit = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    radius = 1 + 0.08 * np.sin(3 * unit[:, 0]) * np.cos(2 * unit[:, 1] + unit[:, 2])
    return unit * radius[:, None]


def make_pki(folder: str) -> dict:
    """A throwaway CA (ca.pem) and a server certificate it signs for 127.0.0.1 and localhost
    (server.pem, server.key), made with openssl; raises FileNotFoundError without openssl."""
    openssl = shutil.which("openssl")
    if openssl is None:
        raise FileNotFoundError("openssl")
    path = lambda name: os.path.join(folder, name)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    run = lambda *args: subprocess.run([openssl, *args], check=True, capture_output=True)
    run("req", "-x509", *ec, "-keyout", path("ca.key"), "-out", path("ca.pem"), "-days", "2",
        "-subj", "/CN=mps test CA", "-addext", "basicConstraints=critical,CA:TRUE")
    run("req", *ec, "-keyout", path("server.key"), "-out", path("server.csr"),
        "-subj", "/CN=localhost")
    with open(path("server.ext"), "w") as f:
        f.write("subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n")
    run("x509", "-req", "-in", path("server.csr"), "-CA", path("ca.pem"), "-CAkey", path("ca.key"),
        "-set_serial", "2", "-days", "2", "-out", path("server.pem"), "-extfile", path("server.ext"))
    return {name: path(name) for name in ("ca.pem", "server.pem", "server.key")}
