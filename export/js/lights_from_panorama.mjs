// Lights from a panorama's pixels with lightfit's exported models, in onnxruntime-node.
//
//   node lights_from_panorama.mjs MODELS PIXELS WIDTH HEIGHT
//
// MODELS: a folder written by `lightfit export-onnx` (probe.onnx, fit.onnx). PIXELS: the
// panorama's linear RGB pixels as raw little-endian float32, row by row from the top, R G B
// interleaved (HEIGHT x WIDTH x 3; WIDTH a multiple of 128, HEIGHT of 64). Prints the lights
// as JSON: ambient [r, g, b], lights [{direction [x, y, z], rgb [r, g, b]}] (unsorted) and
// rel_rmse. onnxruntime-web runs the same two models with the same calls.

import { readFile } from "node:fs/promises";

import * as ort from "onnxruntime-node";

const [models, pixelsPath, width, height] = process.argv.slice(2);
const bytes = await readFile(pixelsPath);
const pixels = new Float32Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.length));

const probe = await ort.InferenceSession.create(`${models}/probe.onnx`);
const fit = await ort.InferenceSession.create(`${models}/fit.onnx`);
const image = new ort.Tensor("float32", pixels, [1, Number(height), Number(width), 3]);
// probe.onnx's second output, the true IBL at the dense normals, is what fit.onnx judges its
// refined starts by (as `lightfit fit` does).
const { probe_radiance, dense_radiance } = await probe.run({ pixels: image });
const { ambient, directions, radiance, rel_rmse } = await fit.run({ probe_radiance, dense_radiance });

const lights = [];
for (let k = 0; k < directions.dims[1]; k++) {
  lights.push({
    direction: Array.from(directions.data.slice(3 * k, 3 * k + 3)),
    rgb: Array.from(radiance.data.slice(3 * k, 3 * k + 3)),
  });
}
console.log(JSON.stringify({ ambient: Array.from(ambient.data), lights, rel_rmse: rel_rmse.data[0] }));
