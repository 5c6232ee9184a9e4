// Decoding a level's payload into typed arrays: raw float32 (positions, then normals) or Draco
// (draco3d's wasm decoder, loaded once, on first use). A level decodes to
// { positions, normals, colours }: Float32Arrays of 3 per point, normals and colours null where the
// payload has none (colours are read from a Draco COLOR attribute, 0..1, for the colour shading).
import createDracoDecoderModule from "draco3d/draco_decoder_nodejs.js";
import { LevelEncoding } from "../gen/mps/v1/mps_pb.js";

function decodeRaw(bytes, count, hasNormals) {
  // A fresh copy is 4-byte aligned; the payload is little endian, as every browser's floats.
  const all = new Float32Array(bytes.slice().buffer);
  if (all.length !== count * (hasNormals ? 6 : 3)) throw new Error("raw payload size mismatch");
  return {
    positions: all.subarray(0, count * 3),
    normals: hasNormals ? all.subarray(count * 3) : null,
    colours: null,
  };
}

let dracoModule = null;
// Starts loading the decoder (the page calls it before the first level arrives).
export function loadDraco() {
  dracoModule ??= fetch("draco_decoder.wasm")
    .then((r) => r.arrayBuffer())
    .then((wasmBinary) => createDracoDecoderModule({ wasmBinary }));
  return dracoModule;
}

// One attribute of all points as 3 floats per point (the first 3 components; a colour's
// integers scaled to 0..1), or null where the cloud has none.
function readAttribute(m, decoder, cloud, type) {
  const id = decoder.GetAttributeId(cloud, m[type]);
  if (id < 0) return null;
  const attribute = decoder.GetAttribute(cloud, id);
  const n = cloud.num_points();
  const components = attribute.num_components();
  const byteLength = n * components * 4;
  const pointer = m._malloc(byteLength);
  try {
    decoder.GetAttributeDataArrayForAllPoints(cloud, attribute, m.DT_FLOAT32, byteLength, pointer);
    const all = new Float32Array(m.HEAPF32.buffer, pointer, n * components);
    const out = new Float32Array(n * 3);
    // Draco converts integer colours to their integer values as floats.
    const type_ = attribute.data_type();
    const scale = type !== "COLOR" ? 1 : type_ === m.DT_UINT8 ? 1 / 255 : type_ === m.DT_UINT16 ? 1 / 65535 : 1;
    for (let i = 0; i < n; i++)
      for (let c = 0; c < 3; c++) out[3 * i + c] = (c < components ? all[components * i + c] : 0) * scale;
    return out;
  } finally {
    m._free(pointer);
  }
}

async function decodeDraco(bytes) {
  const m = await loadDraco();
  const decoder = new m.Decoder();
  const buffer = new m.DecoderBuffer();
  const cloud = new m.PointCloud();
  try {
    buffer.Init(new Int8Array(bytes.buffer, bytes.byteOffset, bytes.byteLength), bytes.byteLength);
    const status = decoder.DecodeBufferToPointCloud(buffer, cloud);
    if (!status.ok()) throw new Error(`draco: ${status.error_msg()}`);
    return {
      positions: readAttribute(m, decoder, cloud, "POSITION"),
      normals: readAttribute(m, decoder, cloud, "NORMAL"),
      colours: readAttribute(m, decoder, cloud, "COLOR"),
    };
  } finally {
    m.destroy(cloud);
    m.destroy(buffer);
    m.destroy(decoder);
  }
}

export function decodeLevel(chunk, bytes) {
  const count = Number(chunk.pointCount);
  switch (chunk.encoding) {
    case LevelEncoding.RAW_FLOAT32:
      return decodeRaw(bytes, count, chunk.hasNormals);
    case LevelEncoding.DRACO:
      return decodeDraco(bytes);
    default:
      throw new Error(`level ${chunk.level}: encoding ${LevelEncoding[chunk.encoding]} not decoded here`);
  }
}
