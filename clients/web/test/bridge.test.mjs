// The bridge alone, against a stand-in gRPC upstream that reports what reached it: the
// authorization header passes through (the caller's, else --token's), so do the deadline and the
// messages, and an upstream error comes back with its code, message and ErrorInfo.
//
//   node --test test/bridge.test.mjs
import { spawn } from "node:child_process";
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
