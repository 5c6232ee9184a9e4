// Generates the JavaScript descriptors of proto/mps/v1/mps.proto into gen/ with Debian's protoc
// and @bufbuild/protoc-gen-es. Nothing generated is committed.
import { execFileSync } from "node:child_process";
import { mkdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const web = join(dirname(fileURLToPath(import.meta.url)), "..");
// MPS_PROTO_ROOT: the checkout's proto/ when this runs from a staged copy (npm-install.sh STAGE).
const protoRoot = process.env.MPS_PROTO_ROOT || join(web, "..", "..", "proto");
const out = join(web, "gen");
mkdirSync(out, { recursive: true });
execFileSync(
  process.env.PROTOC || "protoc",
  [
    `--plugin=protoc-gen-es=${join(web, "node_modules", ".bin", "protoc-gen-es")}`,
    `--es_out=${out}`,
    "--es_opt=target=js,import_extension=js",
    `--proto_path=${protoRoot}`,
    "mps/v1/mps.proto",
  ],
  { stdio: "inherit" },
);
