// The viewer's bridge: serves the page and translates the browser's Connect protocol (HTTP/1.1,
// binary protobuf) into gRPC calls to mps-server. It holds no model logic: every method of
// mps.v1.Mps is forwarded by one generic function built from the service descriptor, with the
// caller's deadline, cancellation and authorization header, and the hierarchy a call names as
// mps-hierarchy metadata (for a router in front of replicas); errors (code, message and the
// ErrorInfo details) come back as the server sent them.
//
//   node bridge/bridge.mjs --server HOST:PORT [--listen 127.0.0.1:8080] [--token T] [--ca FILE]
//                          [--cert FILE --key FILE]
//
// --token adds "authorization: Bearer T" to calls that carry no authorization of their own (for
// mps-server --tokens, which answers UNAUTHENTICATED without one); --ca makes the upstream
// connection TLS, verified against FILE (mps-server --tls-cert), and --cert/--key present a client
// certificate (mps-server --tls-client-ca). The bridge checks no token itself: whoever reaches it
// calls with its --token, so listen on loopback or give each user their own authorization header.
// The first line on stdout is "listening on http://HOST:PORT".
import { readFileSync, realpathSync } from "node:fs";
import http from "node:http";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { ConnectError, createClient } from "@connectrpc/connect";
import { connectNodeAdapter, createGrpcTransport } from "@connectrpc/connect-node";
import { Mps } from "../gen/mps/v1/mps_pb.js";

const usage =
  "usage: bridge.mjs --server HOST:PORT [--listen HOST:PORT] [--token TOKEN] [--ca FILE] " +
  "[--cert FILE --key FILE]";

function parseArgs(argv) {
  const options = { server: "", listen: "127.0.0.1:8080", token: "", ca: "", cert: "", key: "" };
  for (let i = 0; i < argv.length; i++) {
    const name = argv[i].replace(/^--/, "");
    if (name === "help" || name === "h") {
      console.log(usage);
      process.exit(0);
    }
    if (!(name in options) || i + 1 >= argv.length) {
      console.error(`bridge: bad argument ${argv[i]}\n${usage}`);
      process.exit(2);
    }
    options[name] = argv[++i];
  }
  if (!options.server) {
    console.error(`bridge: --server is required\n${usage}`);
    process.exit(2);
  }
  if (!options.cert !== !options.key) {
    console.error(`bridge: --cert and --key go together\n${usage}`);
    process.exit(2);
  }
  return options;
}

// Headers that travel from the browser to mps-server.
const forwardedHeaders = ["authorization", "mps-hierarchy"];

function callOptions(context, token, input) {
  const headers = new Headers();
  for (const name of forwardedHeaders) {
    const value = context.requestHeader.get(name);
    if (value !== null) headers.set(name, value);
  }
  if (token && !headers.has("authorization")) headers.set("authorization", `Bearer ${token}`);
  // Every request that names a hierarchy has it in `id` (an upload's stream names none).
  if (typeof input?.id === "string" && input.id !== "" && !headers.has("mps-hierarchy")) {
    headers.set("mps-hierarchy", input.id);
  }
  return { headers, signal: context.signal, timeoutMs: context.timeoutMs() };
}

// An upstream error as the browser gets it: code, message and details, without the gRPC
// response's own headers (content-type: application/grpc, grpc-status ...), which would replace
// the Connect error's and leave a unary error unreadable ("HTTP 404").
function relayed(error) {
  const e = ConnectError.from(error);
  for (const name of [...e.metadata.keys()]) {
    if (name.startsWith("grpc-") || name.startsWith("content-") || name === "date") {
      e.metadata.delete(name);
    }
  }
  return e;
}

// One forwarding implementation per method of `service`, by its kind alone.
export function forwarder(service, client, token) {
  const implementation = {};
  for (const method of service.methods) {
    const call = client[method.localName];
    switch (method.methodKind) {
      case "unary":
      case "client_streaming":
        implementation[method.localName] = async (input, context) => {
          try {
            return await call(input, callOptions(context, token, input));
          } catch (error) {
            throw relayed(error);
          }
        };
        break;
      case "server_streaming":
      case "bidi_streaming":
        implementation[method.localName] = async function* (input, context) {
          try {
            yield* call(input, callOptions(context, token, input));
          } catch (error) {
            throw relayed(error);
          }
        };
        break;
    }
  }
  return implementation;
}

const dist = join(dirname(fileURLToPath(import.meta.url)), "..", "dist");
const staticFiles = {
  "/": ["index.html", "text/html; charset=utf-8"],
  "/index.html": ["index.html", "text/html; charset=utf-8"],
  "/viewer.js": ["viewer.js", "text/javascript; charset=utf-8"],
  "/viewer.js.map": ["viewer.js.map", "application/json"],
  "/draco_decoder.wasm": ["draco_decoder.wasm", "application/wasm"],
};

function serveStatic(request, response) {
  const path = new URL(request.url ?? "/", "http://localhost").pathname;
  const entry = request.method === "GET" || request.method === "HEAD" ? staticFiles[path] : null;
  if (!entry) {
    response.writeHead(404, { "content-type": "text/plain" }).end("not found\n");
    return;
  }
  let body;
  try {
    body = readFileSync(join(dist, entry[0]));
  } catch {
    response.writeHead(500, { "content-type": "text/plain" }).end("page not built (npm run build)\n");
    return;
  }
  response.writeHead(200, { "content-type": entry[1], "cache-control": "no-cache" });
  response.end(request.method === "HEAD" ? undefined : body);
}

function main() {
  const options = parseArgs(process.argv.slice(2));
  const tls = Boolean(options.ca || options.cert);
  const nodeOptions = {};
  if (options.ca) nodeOptions.ca = readFileSync(options.ca);
  if (options.cert) {
    nodeOptions.cert = readFileSync(options.cert);
    nodeOptions.key = readFileSync(options.key);
  }
  const transport = createGrpcTransport({
    baseUrl: `${tls ? "https" : "http"}://${options.server}`,
    nodeOptions,
  });
  const client = createClient(Mps, transport);
  const handler = connectNodeAdapter({
    routes: (router) => router.service(Mps, forwarder(Mps, client, options.token)),
    fallback: serveStatic,
    // Levels are floats, which gzip hardly shrinks: compressing them cost more time than it saved
    // (a 30k-point stream through the bridge took 2.3x as long).
    acceptCompression: [],
  });
  const at = options.listen.lastIndexOf(":");
  const server = http.createServer(handler);
  const host = options.listen.slice(0, at).replace(/^\[(.*)\]$/, "$1"); // [::1] -> ::1
  server.listen(Number(options.listen.slice(at + 1)), host, () => {
    const { address, port } = server.address();
    console.log(`listening on http://${address.includes(":") ? `[${address}]` : address}:${port}`);
  });
  const stop = () => {
    server.close(() => process.exit(0));
    server.closeAllConnections(); // followed streams stay open otherwise
  };
  process.on("SIGTERM", stop);
  process.on("SIGINT", stop);
}

// Run as a program (not imported by a test): node resolves the module's symlinks, so the path it
// was started by is compared resolved too; else a bridge started through a link exits 0 unheard.
if (process.argv[1] && realpathSync(process.argv[1]) === fileURLToPath(import.meta.url)) main();
