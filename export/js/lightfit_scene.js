// Loads a scene written by `lightfit export --format threejs` with its images, in a browser or
// any runtime with fetch.
//
//   import { loadLightfitScene } from "./lightfit_scene.js";
//   const scene = await loadLightfitScene("scene/studio.json");
//
// ObjectLoader builds the lights (DirectionalLights casting shadows, and in the paper's mode a
// LightProbe or an AmbientLight). The JSON cannot hold an OpenEXR image, so the scene's
// userData.lightfit names them, relative to the JSON file: `background` (the panorama, shown
// to the camera in both modes) and `environment` (residual mode only: the residual, which
// lights the scene beside the lights; null in the paper's mode, whose lights and ambient stand
// for all of the panorama's light). Both are equirectangular (EquirectangularReflectionMapping,
// linear colours), read by three's EXRLoader (.exr, as float) or HDRLoader (.hdr); the scene's
// backgroundRotation / environmentRotation, written by lightfit, line them up with the lights.
// A panorama of another layout (a cube map, a mirror ball) is left out of the background.

import * as THREE from "three";
import { EXRLoader } from "three/addons/loaders/EXRLoader.js";
import { HDRLoader } from "three/addons/loaders/HDRLoader.js";

export async function loadEquirect(url) {
  const loader = /\.hdr$/i.test(url)
    ? new HDRLoader().setDataType(THREE.FloatType)
    : new EXRLoader().setDataType(THREE.FloatType);
  const texture = await loader.loadAsync(url);
  texture.mapping = THREE.EquirectangularReflectionMapping;
  texture.colorSpace = THREE.LinearSRGBColorSpace;
  return texture;
}

export async function loadLightfitScene(url, { loadTexture = loadEquirect } = {}) {
  const base = new URL(url, globalThis.location?.href ?? "file:///");
  const data = await (await fetch(base)).json();
  const scene = new THREE.ObjectLoader().parse(data);
  const lightfit = scene.userData.lightfit ?? {};
  const projection = lightfit.record?.projection ?? "latlong";
  const resolve = (ref) => new URL(ref, base).href;
  const [background, environment] = await Promise.all([
    lightfit.background && projection === "latlong"
      ? loadTexture(resolve(lightfit.background.ref))
      : null,
    lightfit.environment ? loadTexture(resolve(lightfit.environment.ref)) : null,
  ]);
  scene.background = background;
  scene.environment = environment;
  return scene;
}
