// Bundles the page (src/viewer.js with three, draco3d and connect-web) into dist/ with esbuild,
// and copies index.html and draco3d's decoder wasm beside it. The bridge serves dist/ as it is.
import { build } from "esbuild";
import { copyFileSync, mkdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const web = join(dirname(fileURLToPath(import.meta.url)), "..");
const dist = join(web, "dist");
mkdirSync(dist, { recursive: true });
await build({
  entryPoints: [join(web, "src", "viewer.js")],
  outfile: join(dist, "viewer.js"),
  bundle: true,
  format: "esm",
  platform: "browser",
  target: "es2022",
  minify: true,
  sourcemap: true,
  // draco3d's Emscripten glue requires fs and path only when it runs under Node.
  external: ["fs", "path"],
  logLevel: "warning",
});
copyFileSync(join(web, "src", "index.html"), join(dist, "index.html"));
copyFileSync(join(web, "node_modules", "draco3d", "draco_decoder.wasm"), join(dist, "draco_decoder.wasm"));
