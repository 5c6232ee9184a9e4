// The bridge alone, against a stand-in gRPC upstream that reports what reached it: the
// authorization header passes through (the caller's, else --token's), so do the deadline and the
// messages, and an upstream error comes back with its code, message and ErrorInfo. Then against a
// real mps-server ($MPS_SERVER_BIN) with --tokens over TLS (a CA made here with openssl), reached
// with --ca and --token.
//
//   node --test test/bridge.test.mjs
import { execFileSync, spawn } from "node:child_process";
import { cpSync, existsSync, mkdirSync, mkdtempSync, readdirSync, realpathSync, rmSync, statSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import http2 from "node:http2";
import { after, before, test } from "node:test";
import assert from "node:assert/strict";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { Code, ConnectError, createClient } from "@connectrpc/connect";
import { connectNodeAdapter, createConnectTransport } from "@connectrpc/connect-node";
import { ErrorInfoSchema, ErrorInfo_Reason, Mps } from "../gen/mps/v1/mps_pb.js";

const web = join(dirname(fileURLToPath(import.meta.url)), "..");
let upstream;
let bridge;
let client;

// Starts a program whose first line on stdout is "listening on ADDRESS"; resolves to
// [child, ADDRESS].
function started(command, argv) {
  const child = spawn(command, argv, { stdio: ["ignore", "pipe", "inherit"] });
  return new Promise((resolve, reject) => {
    let out = "";
    child.stdout.on("data", (d) => {
      out += d;
      const m = out.match(/listening on (\S+)/);
      if (m) resolve([child, m[1]]);
    });
    child.on("exit", (code) => reject(new Error(`${command} exited with ${code}`)));
  });
}

before(async () => {
  upstream = http2.createServer(
    connectNodeAdapter({
      routes: (router) =>
        router.service(Mps, {
          // name: the authorization header received; inputPoints: the deadline left, in ms.
          getInfo: (request, context) => ({
            id: request.id,
            name: context.requestHeader.get("authorization") ?? "",
            inputPoints: BigInt(context.timeoutMs() ?? 0),
          }),
          async *streamLevels(request) {
            yield { id: request.id, version: 3n };
            throw new ConnectError("no hierarchy", Code.NotFound, undefined, [
              { desc: ErrorInfoSchema, value: { reason: ErrorInfo_Reason.HIERARCHY_NOT_FOUND, id: request.id } },
            ]);
          },
        }),
    }),
  );
  await new Promise((resolve) => upstream.listen(0, "127.0.0.1", resolve));
  bridge = spawn(process.execPath, [join(web, "bridge", "bridge.mjs"), "--server", `127.0.0.1:${upstream.address().port}`,
    "--listen", "127.0.0.1:0", "--token", "bridge-token"], { stdio: ["ignore", "pipe", "inherit"] });
  const url = await new Promise((resolve, reject) => {
    let out = "";
    bridge.stdout.on("data", (d) => {
      out += d;
      const m = out.match(/listening on (\S+)/);
      if (m) resolve(m[1]);
    });
    bridge.on("exit", (code) => reject(new Error(`bridge exited with ${code}`)));
  });
  client = createClient(Mps, createConnectTransport({ baseUrl: url, httpVersion: "1.1", useBinaryFormat: true }));
});

after(() => {
  bridge?.kill("SIGTERM");
  upstream?.close();
});

test("the caller's authorization header and deadline reach the server", async () => {
  const info = await client.getInfo({ id: "h1" }, { headers: { authorization: "Bearer caller" }, timeoutMs: 30_000 });
  assert.equal(info.id, "h1");
  assert.equal(info.name, "Bearer caller");
  assert.ok(info.inputPoints > 20_000n && info.inputPoints <= 30_000n, `deadline left ${info.inputPoints} ms`);
});

test("--token stands in when the caller sends no authorization", async () => {
  const info = await client.getInfo({ id: "h2" }, { timeoutMs: 30_000 });
  assert.equal(info.name, "Bearer bridge-token");
});

test("a stream's messages, then its error with the ErrorInfo, come back", async () => {
  const received = [];
  await assert.rejects(
    (async () => {
      for await (const m of client.streamLevels({ id: "h3" }, { timeoutMs: 30_000 })) received.push(m);
    })(),
    (error) => {
      const e = ConnectError.from(error);
      assert.equal(e.code, Code.NotFound);
      assert.equal(e.rawMessage, "no hierarchy");
      const [info] = e.findDetails(ErrorInfoSchema);
      assert.equal(info?.reason, ErrorInfo_Reason.HIERARCHY_NOT_FOUND);
      assert.equal(info?.id, "h3");
      return true;
    },
  );
  assert.deepEqual(received.map((m) => [m.id, m.version]), [["h3", 3n]]);
});

const serverBin = process.env.MPS_SERVER_BIN;
let openssl = "";
try {
  execFileSync("openssl", ["version"], { stdio: "ignore" });
  openssl = "openssl";
} catch {}

test("through --ca and --token to mps-server --tokens over TLS", {
  skip: !serverBin || !existsSync(serverBin) ? "MPS_SERVER_BIN not set" : !openssl ? "no openssl" : false,
}, async () => {
  const dir = mkdtempSync(join(tmpdir(), "mps-bridge-"));
  const path = (name) => join(dir, name);
  const ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"];
  const run = (...args) => execFileSync(openssl, args, { stdio: "ignore" });
  run("req", "-x509", ...ec, "-keyout", path("ca.key"), "-out", path("ca.pem"), "-days", "2",
    "-subj", "/CN=mps test CA", "-addext", "basicConstraints=critical,CA:TRUE");
  run("req", ...ec, "-keyout", path("server.key"), "-out", path("server.csr"), "-subj", "/CN=localhost");
  writeFileSync(path("server.ext"), "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n");
  run("x509", "-req", "-in", path("server.csr"), "-CA", path("ca.pem"), "-CAkey", path("ca.key"),
    "-set_serial", "2", "-days", "2", "-out", path("server.pem"), "-extfile", path("server.ext"));
  writeFileSync(path("tokens"), "web-reader-token-0001 web reader\n", { mode: 0o600 });
  const children = [];
  try {
    const [server, address] = await started(serverBin, ["--listen", "127.0.0.1:0", "--store", "memory", "--tokens", path("tokens"),
      "--tls-cert", path("server.pem"), "--tls-key", path("server.key")]);
    children.push(server);
    const [secured, url] = await started(process.execPath, [join(web, "bridge", "bridge.mjs"), "--server", address,
      "--listen", "127.0.0.1:0", "--ca", path("ca.pem"), "--token", "web-reader-token-0001"]);
    children.push(secured);
    const through = createClient(Mps, createConnectTransport({ baseUrl: url, httpVersion: "1.1", useBinaryFormat: true }));
    // The bridge's token authenticates: the tenant's (empty) list, and NOT_FOUND for an id.
    const list = await through.list({}, { timeoutMs: 30_000 });
    assert.equal(list.hierarchies.length, 0);
    await assert.rejects(through.getInfo({ id: "h1" }, { timeoutMs: 30_000 }), (error) => {
      assert.equal(ConnectError.from(error).code, Code.NotFound, ConnectError.from(error).message);
      return true;
    });
    // A caller's own authorization wins, and mps-server refuses an unknown token.
    await assert.rejects(
      through.list({}, { headers: { authorization: "Bearer not-a-token-of-this-server" }, timeoutMs: 30_000 }),
      (error) => {
        const e = ConnectError.from(error);
        assert.equal(e.code, Code.Unauthenticated);
        assert.equal(e.findDetails(ErrorInfoSchema)[0]?.reason, ErrorInfo_Reason.AUTHENTICATION_REQUIRED);
        return true;
      },
    );
  } finally {
    for (const child of children) child.kill("SIGTERM");
    rmSync(dir, { recursive: true, force: true });
  }
});

// scripts/viewer.sh from a copy of the checkout's files it uses: it writes nothing into that copy
// (a read-only checkout runs), and with --listen 127.0.0.1:0 prints the URL with the port the
// bridge got, which serves the page. apt-get and sudo are stand-ins that refuse: a test installs
// nothing, and skips where install-deps.sh finds packages missing.
const source = process.env.MPS_SOURCE_DIR;
test("scripts/viewer.sh writes nothing into its checkout and prints the real URL for port 0", {
  timeout: 180_000,
  skip: !source ? "MPS_SOURCE_DIR not set (test/run.sh sets it)" : false,
}, async (t) => {
  const dir = mkdtempSync(join(tmpdir(), "mps-viewer-sh-"));
  const checkout = join(dir, "checkout");
  const copy = (path) => cpSync(join(source, path), join(checkout, path), {
    recursive: true,
    filter: (p) => !/\/(node_modules|gen|dist)$/.test(p),
  });
  ["scripts/viewer.sh", "scripts/install-deps.sh", "clients/web", "proto"].forEach(copy);
  const stubs = join(dir, "stubs");
  mkdirSync(stubs);
  for (const name of ["apt-get", "sudo"]) writeFileSync(join(stubs, name), "#!/bin/sh\nexit 100\n", { mode: 0o755 });
  const before = listing(checkout);
  const viewer = spawn("bash", [join(checkout, "scripts", "viewer.sh"), "--server", "127.0.0.1:1", "--listen", "127.0.0.1:0"], {
    stdio: ["ignore", "pipe", "inherit"],
    detached: true,
    env: {
      ...process.env,
      PATH: `${stubs}:${process.env.PATH}`,
      MPS_WEB_STAGE: join(dir, "stage"),
      // This run's packages, not a second npm install.
      MPS_WEB_NODE_MODULES: realpathSync(join(web, "node_modules")),
    },
  });
  try {
    const url = await new Promise((resolve, reject) => {
      let out = "";
      viewer.stdout.on("data", (d) => {
        out += d;
        const m = out.match(/^viewer: serving for \S+; open (http:\/\/\S+)\/ /m);
        if (m) resolve(m[1]);
      });
      viewer.on("exit", (code) => reject(new Error(`viewer.sh exited with ${code}: ${out}`)));
    }).catch((error) => {
      if (/exited with 100/.test(error.message)) t.skip("install-deps.sh finds packages missing");
      else throw error;
    });
    if (!url) return;
    assert.match(url, /^http:\/\/127\.0\.0\.1:[1-9]\d*$/);
    const page = await (await fetch(`${url}/`)).text();
    assert.match(page, /<title>mps viewer<\/title>/);
    assert.deepEqual(listing(checkout), before);
  } finally {
    process.kill(-viewer.pid, "SIGTERM");
    rmSync(dir, { recursive: true, force: true });
  }
});

// Every file and folder under `root` with its size and modification time.
function listing(root) {
  return readdirSync(root, { recursive: true }).sort().map((p) => {
    const s = statSync(join(root, p));
    return `${p} ${s.size} ${s.mtimeMs}`;
  });
}
