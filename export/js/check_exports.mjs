// Reads exported files with the real JavaScript clients and prints what they see, as JSON.
//
//   node check_exports.mjs FILE...
//
// .gltf / .glb: the Khronos glTF-Validator's report, then three.js's GLTFLoader: every light's
// world direction of travel, colour (linear) and intensity. .json: three.js's ObjectLoader:
// the same for each light (with its shadow camera, and a LightProbe's SH coefficients), the
// scene's environment and background rotations and intensities, and its userData.
// One process for all files, so the tests pay node's start-up once.

import { readFile } from "node:fs/promises";
import path from "node:path";

import validator from "gltf-validator";
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

function lightsOf(root) {
  root.updateMatrixWorld(true);
  const lights = [];
  root.traverse((object) => {
    if (!object.isLight) return;
    const entry = {
      type: object.type,
      name: object.name,
      color: [object.color.r, object.color.g, object.color.b],
      intensity: object.intensity,
    };
    if (object.isDirectionalLight) {
      object.target.updateMatrixWorld(true);
      const from = new THREE.Vector3().setFromMatrixPosition(object.matrixWorld);
      const to = new THREE.Vector3().setFromMatrixPosition(object.target.matrixWorld);
      entry.distance = from.distanceTo(to);
      entry.travel = to.sub(from).normalize().toArray();
      entry.castShadow = object.castShadow;
      const camera = object.shadow.camera;
      entry.shadow = {
        type: camera.type,
        left: camera.left, right: camera.right, top: camera.top, bottom: camera.bottom,
        near: camera.near, far: camera.far,
        mapSize: object.shadow.mapSize.toArray(),
        normalBias: object.shadow.normalBias,
      };
    }
    if (object.isLightProbe) entry.sh = object.sh.toArray();
    entry.userData = object.userData;
    lights.push(entry);
  });
  return lights;
}

async function checkGltf(file, bytes) {
  const report = await validator.validateBytes(new Uint8Array(bytes), {
    uri: path.basename(file),
    externalResourceFunction: () => Promise.reject(new Error("no external resources")),
  });
  const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);
  const gltf = await new Promise((resolve, reject) =>
    new GLTFLoader().parse(buffer, "", resolve, reject),
  );
  return {
    errors: report.issues.numErrors,
    warnings: report.issues.numWarnings,
    infos: report.issues.numInfos,
    messages: report.issues.messages.map((m) => `${m.code}: ${m.message} (${m.pointer})`),
    lights: lightsOf(gltf.scene),
  };
}

function checkThree(bytes) {
  const scene = new THREE.ObjectLoader().parse(JSON.parse(bytes.toString("utf8")));
  return {
    type: scene.type,
    environmentRotation: scene.environmentRotation.toArray(),
    backgroundRotation: scene.backgroundRotation.toArray(),
    environmentIntensity: scene.environmentIntensity,
    backgroundIntensity: scene.backgroundIntensity,
    userData: scene.userData,
    lights: lightsOf(scene),
  };
}

const results = {};
for (const file of process.argv.slice(2)) {
  const bytes = await readFile(file);
  try {
    results[file] = file.endsWith(".json") ? checkThree(bytes) : await checkGltf(file, bytes);
  } catch (error) {
    results[file] = { failure: String(error) };
  }
}
process.stdout.write(JSON.stringify(results));
