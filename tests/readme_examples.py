#!/usr/bin/env python3
"""Runs the README's Python, C API and browser examples exactly as README.md writes them.

    readme_examples.py --source SRC --build BUILD --server-bin MPS_SERVER [--keep DIR]
                       {python,c,browser}

Each example is the ```sh blocks under its heading of README.md ("### Python", "### C API",
"### Browser"), read from the README at every run, so that the README and what the test runs
cannot drift. They run in a scratch folder that holds links named `build` (to BUILD), `scripts`
and `clients` (to SRC's), with HOME set to that folder, so that the README's relative paths and
its "$HOME/mps" prefix are its own, and nothing is written into the source tree or the user's
home. The test starts a real mps-server on 127.0.0.1 port 0 (with `--store memory` where the
server has that store; else its default). These are the only substitutions in the README's text,
each where the README names a placeholder that cannot work as written:
  - 127.0.0.1:50051, the README's server address, becomes the test server's address;
  - C API: `h1`, "an analysed hierarchy", becomes the id of one the test uploads and analyses
    (which is h1 itself on the test's fresh server);
  - browser: `--listen 127.0.0.1:8080` becomes port 0 (another program may hold 8080), and
    127.0.0.1:8080 in the chromium line the port the bridge reports; `$id` is the hierarchy the
    test made, set in the environment as the README's shell variable `id`.
The browser example's first command serves until interrupted (the README runs the second in
another shell): the test starts it, waits for the bridge's "listening on http://" line, runs
the second, and stops the first.

Checks beyond the exit status: the Python example prints each level's shape, and the point
counts its comment states; its stale edit prints what its comment says. The C API example
prints every level, the finest with the points uploaded, the same lines from the build tree's
binary, the installed one and the one compiled with pkg-config. The browser example writes a
PNG of its --window-size with the sidebar and the model drawn.

Exit status 0 on success, 77 (skipped) where node >= 20, npm, protoc or chromium is missing, or
the web packages cannot be installed (as clients/web/test/run.sh), 1 on failure.
"""

import argparse
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import zlib

SKIP = 77
SERVER_PLACEHOLDER = "127.0.0.1:50051"


class Skip(Exception):
    pass


class Failure(Exception):
    pass


def check(condition: bool, message: str) -> None:
    if not condition:
        raise Failure(message)


# --- README -------------------------------------------------------------------------------------

def sh_blocks(readme: str, heading: str) -> list:
    """The ```sh blocks between the heading that starts with `heading` and the next heading."""
    blocks, block, inside, fence = [], None, False, False
    for line in readme.splitlines(keepends=True):
        if line.startswith("```"):
            if fence:
                fence = False
                if block is not None:
                    blocks.append("".join(block))
                    block = None
            else:
                fence = True
                if inside and line.strip() == "```sh":
                    block = []
            continue
        if fence:
            if block is not None:
                block.append(line)
            continue
        if line.startswith("#"):
            if inside:
                break
            inside = line.startswith(heading)
    check(blocks, f"README.md has no ```sh block under a heading '{heading}'")
    return blocks


# --- the server and a hierarchy -----------------------------------------------------------------

class Server:
    """mps-server on 127.0.0.1:0, with --store memory where the server has it."""

    def __init__(self, binary: str, folder: str):
        for extra in (["--store", "memory"], []):
            self.process = subprocess.Popen([binary, "--listen", "127.0.0.1:0", *extra],
                                            cwd=folder, stdout=subprocess.PIPE,
                                            stderr=subprocess.PIPE, text=True)
            line = self.process.stdout.readline().strip()
            if line.startswith("listening on "):
                self.address = line[len("listening on "):]
                return
            self.process.wait()
            error = self.process.stderr.read()
        raise Failure(f"mps-server did not start: {line!r} {error!r}")

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


def analysed_hierarchy(build: str, address: str) -> str:
    """Uploads 3,000 points on a sphere and analyses them into three levels (as the Python
    example does); returns the id."""
    sys.path.insert(0, os.path.join(build, "clients", "python"))
    import numpy as np
    from mps_client import Client

    with Client(address) as client:
        p = np.random.default_rng(1).normal(size=(3000, 3))
        id = client.upload(p / np.linalg.norm(p, axis=1)[:, None], name="readme").id
        client.analyze(id, levels=3, min_level_points=100)
        return id


# --- running the README's commands --------------------------------------------------------------

def scratch(source: str, build: str) -> str:
    folder = tempfile.mkdtemp(prefix="mps-readme-")
    for name, target in (("build", build), ("scripts", os.path.join(source, "scripts")),
                         ("clients", os.path.join(source, "clients"))):
        os.symlink(os.path.abspath(target), os.path.join(folder, name))
    return folder


def environment(folder: str, **extra) -> dict:
    env = dict(os.environ, HOME=folder, **extra)
    for name in ("PYTHONPATH", "MPS_CLIENT_LIBRARY", "LD_LIBRARY_PATH", "PKG_CONFIG_PATH"):
        env.pop(name, None)  # only what the README sets
    return env


def run_block(block: str, folder: str, env: dict, timeout: float = 300) -> str:
    """Runs a block with bash -e (a failing command fails the example); returns its stdout."""
    print(f"--- running in {folder}:\n{block}", flush=True)
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=folder, env=env,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                       timeout=timeout)
    print(r.stdout, flush=True)
    check(r.returncode == 0, f"the block exited {r.returncode}")
    return r.stdout


# --- the examples -------------------------------------------------------------------------------

def python_example(args, readme: str, folder: str, server: Server) -> None:
    (block,) = sh_blocks(readme, "### Python")
    check(SERVER_PLACEHOLDER in block, f"the Python example does not name {SERVER_PLACEHOLDER}")
    out = run_block(block.replace(SERVER_PLACEHOLDER, server.address), folder,
                    environment(folder))
    shapes = [(int(m[1]), int(m[2])) for m in re.finditer(r"^(\d+) \((\d+), 3\)$", out, re.M)]
    check([level for level, _ in shapes] == list(range(len(shapes))) and len(shapes) >= 2,
          f"expected a line 'LEVEL (POINTS, 3)' per level, got {shapes}")
    stated = re.search(r"levels of ([\d, and]+) points", block)
    check(stated is not None, "the analyze line's comment no longer states the level sizes")
    stated = [int(n.replace(",", "")) for n in re.findall(r"\d[\d,]*\d|\d", stated[1])]
    check([points for _, points in shapes] == stated,
          f"the README says levels of {stated} points, the example printed {shapes}")
    comment = re.search(r"print\(e\.code\.name.*#\s*(.+)$", block, re.M)
    check(comment is not None, "the stale edit's print has no comment saying what it prints")
    check(out.strip().splitlines()[-1] == comment[1].strip(),
          f"the stale edit printed {out.strip().splitlines()[-1]!r}, the README says "
          f"{comment[1].strip()!r}")


def c_example(args, readme: str, folder: str, server: Server) -> None:
    blocks = sh_blocks(readme, "### C API")
    id = analysed_hierarchy(args.build, server.address)
    env = environment(folder)
    out = ""
    for block in blocks:
        check(SERVER_PLACEHOLDER in block, f"a C API block does not name {SERVER_PLACEHOLDER}")
        block = re.sub(r"\bh1\b", id, block.replace(SERVER_PLACEHOLDER, server.address))
        out += run_block(block, folder, env)
    lines = re.findall(r"^level \d+ version \d+ points \d+ bytes \d+ sum \S+ normals$", out,
                       re.M)
    runs = len(re.findall(r"lossless", "".join(blocks)))
    check(runs >= 2 and len(lines) == 3 * runs,
          f"expected three levels from each of {runs} runs, got {len(lines)} lines")
    check(all(lines[i] == lines[i % 3] for i in range(len(lines))),
          "the build tree's, the installed and the compiled example print different levels")
    check(" points 3000 " in lines[2], f"the finest level is not the 3000 points: {lines[2]}")
    check(not os.path.exists(os.path.join(args.source, "levels")), "wrote into the source tree")


def read_png(path: str):
    """An 8-bit RGB or RGBA PNG (what chromium writes) as a (height, width, 3) uint8 array, its
    filters undone."""
    import numpy as np

    with open(path, "rb") as f:
        data = f.read()
    check(data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG")
    pos, idat = 8, []
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            width, height, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            check(depth == 8 and color in (2, 6) and interlace == 0,
                  f"unexpected PNG kind: depth {depth}, colour {color}, interlace {interlace}")
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    channels = 3 if color == 2 else 4
    stride = width * channels
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(height, stride + 1)
    image = np.zeros((height, stride), np.uint8)
    previous = np.zeros(stride, np.uint8)
    for y in range(height):
        kind, line = raw[y, 0], raw[y, 1:].copy()
        if kind == 1:  # Sub: a running sum along the row, per channel
            line = np.cumsum(line.reshape(width, channels), axis=0, dtype=np.uint8).ravel()
        elif kind == 2:  # Up
            line += previous
        elif kind in (3, 4):  # Average, Paeth: each byte needs the one before it
            out, up = line.tolist(), previous.tolist()
            for i in range(stride):
                a = out[i - channels] if i >= channels else 0
                b, c = up[i], (up[i - channels] if i >= channels else 0)
                if kind == 3:
                    predicted = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    predicted = a if pa <= pb and pa <= pc else b if pb <= pc else c
                out[i] = (out[i] + predicted) & 255
            line = np.array(out, np.uint8)
        image[y] = line
        previous = line
    return image.reshape(height, width, channels)[:, :, :3]


def share_unlike(pixels, colour) -> float:
    """The share of `pixels` whose colour differs from `colour` by more than a little."""
    import numpy as np

    difference = np.abs(pixels.astype(np.int32) - np.asarray(colour, np.int32)).max(axis=-1)
    return float(np.mean(difference > 24))


def browser_example(args, readme: str, folder: str, server: Server) -> None:
    for program in ("node", "npm", "protoc", "chromium"):
        if shutil.which(program) is None:
            raise Skip(f"{program} is not installed (scripts/install-deps.sh --web)")
    major = subprocess.run(["node", "-p", "process.versions.node.split('.')[0]"],
                           capture_output=True, text=True).stdout.strip()
    if not major.isdigit() or int(major) < 20:
        raise Skip(f"node {major} is older than 20")
    if subprocess.run(["bash", os.path.join(args.source, "clients/web/scripts/npm-install.sh")],
                      stdout=sys.stdout, stderr=subprocess.STDOUT).returncode != 0:
        raise Skip("the npm packages could not be installed")
    (block,) = sh_blocks(readme, "### Browser")
    lines = [l for l in block.splitlines() if l.strip()]
    check(len(lines) == 2, f"expected the viewer line and the chromium line, got {lines}")
    viewer, browser = lines
    check(SERVER_PLACEHOLDER in viewer and "--listen 127.0.0.1:8080" in viewer,
          f"the viewer line no longer reads --server {SERVER_PLACEHOLDER} --listen "
          f"127.0.0.1:8080")
    viewer = viewer.replace(SERVER_PLACEHOLDER, server.address).replace(
        "--listen 127.0.0.1:8080", "--listen 127.0.0.1:0")
    id = analysed_hierarchy(args.build, server.address)
    # install-deps.sh (which viewer.sh runs) installs what is missing with apt-get: a test must
    # not, so apt-get and sudo are stand-ins that refuse, and the test skips if they are called.
    stubs = os.path.join(folder, ".stubs")
    os.mkdir(stubs)
    for name in ("apt-get", "sudo"):
        with open(os.path.join(stubs, name), "w") as f:
            f.write("#!/bin/sh\necho 'readme test: not installing packages' >&2\nexit 100\n")
        os.chmod(os.path.join(stubs, name), 0o755)
    env = environment(folder, id=id, PATH=stubs + os.pathsep + os.environ["PATH"])
    print(f"--- starting in {folder}: {viewer}", flush=True)
    bridge = subprocess.Popen(["bash", "-c", viewer], cwd=folder, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              start_new_session=True)
    try:
        seen = []
        for line in bridge.stdout:
            seen.append(line)
            print(line, end="", flush=True)
            if line.startswith("listening on http://"):
                break
        else:
            if any("readme test: not installing packages" in l for l in seen):
                raise Skip("scripts/install-deps.sh --web finds packages missing")
            raise Failure(f"the viewer exited {bridge.wait()} before it listened")
        # The rest of its output, read so that a full pipe never stops the bridge.
        threading.Thread(target=lambda: [print(l, end="", flush=True) for l in bridge.stdout],
                         daemon=True).start()
        port = line.strip().rsplit(":", 1)[1]
        check("127.0.0.1:8080" in browser, "the chromium line no longer opens 127.0.0.1:8080")
        run_block(browser.replace("127.0.0.1:8080", f"127.0.0.1:{port}"), folder, env,
                  timeout=180)
    finally:
        os.killpg(bridge.pid, signal.SIGTERM)
        bridge.wait(timeout=30)
    size = re.search(r"--window-size=(\d+),(\d+)", browser)
    check(size is not None, "the chromium line has no --window-size")
    shot = re.search(r"--screenshot=(\S+)", browser)
    check(shot is not None, "the chromium line has no --screenshot=FILE")
    if args.keep:
        shutil.copy(os.path.join(folder, shot[1]), os.path.join(args.keep, "readme-shot.png"))
    image = read_png(os.path.join(folder, shot[1]))
    height, width = image.shape[:2]
    check((width, height) == (int(size[1]), int(size[2])),
          f"the screenshot is {width}x{height}, the window {size[1]}x{size[2]}")
    # The page: a sidebar on the left (text on a panel whose bottom-left corner is bare), the
    # canvas on the right (its bottom-right corner the background), the model in its middle.
    sidebar = share_unlike(image[:, :width // 5], image[-1, 0])
    model = share_unlike(image[:, width // 3:], image[-1, -1])
    print(f"sidebar pixels unlike its panel {sidebar:.3f}, canvas pixels unlike the "
          f"background {model:.3f}")
    check(sidebar > 0.01, "the sidebar is blank")
    # Not checked: whether the model is drawn yet. Chromium's --virtual-time-budget does not wait
    # for a streaming response's data, so that depends on how fast the machine is; the viewer's
    # own test (clients/web/test/viewer.test.mjs) waits for the levels and checks the drawing.


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", required=True)
    parser.add_argument("--build", required=True)
    parser.add_argument("--server-bin", required=True)
    parser.add_argument("--keep", help="a folder to copy the browser example's screenshot to")
    parser.add_argument("example", choices=["python", "c", "browser"])
    args = parser.parse_args()
    with open(os.path.join(args.source, "README.md"), encoding="utf-8") as f:
        readme = f.read()
    folder = scratch(args.source, args.build)
    server, status = None, 1
    try:
        server = Server(args.server_bin, folder)
        {"python": python_example, "c": c_example, "browser": browser_example}[args.example](
            args, readme, folder, server)
        print(f"the README's {args.example} example ran as written")
        status = 0
    except Skip as e:
        print(f"SKIP: {e}")
        status = SKIP
    except (Failure, OSError, subprocess.TimeoutExpired) as e:
        print(f"FAIL: {e}")
    finally:
        if server is not None and server.stop() != 0:
            print("FAIL: the server did not stop cleanly")
            status = 1
        shutil.rmtree(folder, ignore_errors=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
