#!/usr/bin/env python3
"""Peak RSS of mps-server over one upload (issue 29 §2: an upload is stored as it arrives).

Generates a model of N points (a Fibonacci sphere with its normals, binary float32 PLY, fixed),
starts mps-server on loopback with a SQLite store in a scratch folder at --memory-budget-mb,
uploads the file once with `mps upload` (--raw: the PLY as it is, which the server stores as it
arrives; without, the CLI's float32 Draco, which it decodes whole), and prints the server's
VmHWM (/proc/PID/status) before and after, the upload's outcome and its wall time. A figure for
bench/SERVICE_RESULTS.md, not a timed test.

  bench/upload_rss.py --server build/server/mps-server --client build/client/mps \
      --points 5000000 --budget-mb 64 [--draco] [--attributes] [--keep-model PATH]
"""
import argparse
import math
import os
import subprocess
import sys
import tempfile
import time


def write_sphere_ply(path, n, scratch, attributes=False):
    """bench/sphere_ply.c, compiled here (little-endian machines)."""
    source = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sphere_ply.c")
    binary = os.path.join(scratch, "sphere_ply")
    subprocess.run(["cc", "-O2", "-o", binary, source, "-lm"], check=True)
    with open(path, "wb") as f:
        subprocess.run([binary, str(n)] + (["attributes"] if attributes else []), stdout=f,
                       check=True)


def peak_rss_kib(pid):
    with open("/proc/%d/status" % pid) as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return -1


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--server", required=True)
    p.add_argument("--client", required=True)
    p.add_argument("--points", type=int, default=5_000_000)
    p.add_argument("--budget-mb", type=int, default=64)
    p.add_argument("--draco", action="store_true", help="upload the CLI's Draco, not --raw PLY")
    p.add_argument("--attributes", action="store_true",
                   help="each vertex with a colour (uchar RGB) and a float intensity too")
    p.add_argument("--keep-model", help="generate the model here once, and reuse it")
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="mps-upload-rss-") as tmp:
        model = a.keep_model or os.path.join(tmp, "model.ply")
        if not os.path.exists(model):
            write_sphere_ply(model, a.points, tmp, a.attributes)
        server = subprocess.Popen(
            [a.server, "--listen", "127.0.0.1:0", "--store", "sqlite:" + os.path.join(tmp, "mps.db"),
             "--memory-budget-mb", str(a.budget_mb),
             "--max-upload-points", str(max(a.points, 5_000_000))],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = server.stdout.readline().strip()
            if not line.startswith("listening on "):
                sys.exit("mps-server said: " + line + server.stderr.read())
            address = line[len("listening on "):]
            time.sleep(0.5)
            at_start = peak_rss_kib(server.pid)
            upload = [a.client, "--server", address, "--timeout", "600", "upload", model]
            if not a.draco:
                upload.insert(len(upload) - 1, "--raw")
            start = time.monotonic()
            done = subprocess.run(upload, capture_output=True, text=True)
            seconds = time.monotonic() - start
            peak = peak_rss_kib(server.pid)
            outcome = done.stdout.strip() or done.stderr.strip().splitlines()[-1]
            print("points %d, %s, %.1f MB, budget %d MiB: server peak RSS %.1f MiB (%.1f at "
                  "start), %.1f s, rc %d: %s" %
                  (a.points, ("Draco (CLI)" if a.draco else "binary PLY (--raw)") +
                   (" with colour and intensity" if a.attributes else ""),
                   os.path.getsize(model) / 1e6, a.budget_mb, peak / 1024, at_start / 1024,
                   seconds, done.returncode, outcome))
        finally:
            server.terminate()
            server.wait(timeout=30)


if __name__ == "__main__":
    main()
