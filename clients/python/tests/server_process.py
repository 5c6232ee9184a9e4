"""Starts mps-server ($MPS_SERVER_BIN) on a free loopback port, as the C++ e2e tests do."""

import os
import signal
import subprocess

import numpy as np


class ServerProcess:
    def __init__(self, *extra: str):
        binary = os.environ.get("MPS_SERVER_BIN")
        if not binary:
            raise RuntimeError("set MPS_SERVER_BIN to the mps-server binary")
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
