// Renders one Gaussian asset in Spark from one camera, reads the frame back and POSTs it to the
// local server that serves this page (tools/webview/spark_render.py).
//
// Query parameters (lengths in the asset file's own units and axes: the SplatMesh sits at the
// identity, so the three.js scene frame IS the file's frame):
//   asset   URL of the .ply / .compressed.ply / .spz / .splat / .sog file (same origin)
//   cams    JSON list of cameras, each {w, h, fovy, pos, quat, near, far}: canvas size in pixels
//           (device pixel ratio forced to 1), vertical field of view in degrees (three.js
//           PerspectiveCamera.fov, aspect w / h), position [x, y, z], orientation [x, y, z, w]
//           (three.js: the camera looks down its -Z with +Y up), clip range
//   bg      clear colour r,g,b,a in [0, 1] (default 0,0,0,0: transparent)
//   spark   JSON of SparkRenderer options (e.g. {"blurAmount":0,"preBlurAmount":0.3})
//   mesh    JSON of SplatMesh options (e.g. {"extSplats":true})
//   post    where to POST the frames (default /result)
// For each camera in turn, once Spark's sort for that view has finished, the frame is drawn,
// read back and POSTed (?i=INDEX): the raw RGBA8 pixels of the WebGL drawing buffer (bottom row
// first, colour premultiplied by alpha, as Spark blends) with an X-Auto3r-Info header of JSON
// about the render. Readiness: after the last one document.title becomes "ready" and
// window.auto3rResult is set ("error: ..." and {error} on a failure, also POSTed).
import * as THREE from "three";
import { SparkRenderer, SplatMesh } from "@sparkjsdev/spark";

const q = new URLSearchParams(location.search);
const nums = (name, fallback) => (q.get(name) ?? fallback).split(",").map(Number);
const json = (name) => (q.has(name) ? JSON.parse(q.get(name)) : {});
const postUrl = q.get("post") ?? "/result";
const nextFrame = () => new Promise((resolve) => requestAnimationFrame(() => resolve()));

async function post(body, info, i) {
  const header = JSON.stringify(info).replace(/[^\x20-\x7e]/g, "?");   // HTTP headers are ASCII
  await fetch(`${postUrl}?i=${i}`, { method: "POST", body, headers: { "X-Auto3r-Info": header } });
}

async function main() {
  const t0 = performance.now();
  const cams = JSON.parse(q.get("cams"));
  const bg = nums("bg", "0,0,0,0");
  const renderer = new THREE.WebGLRenderer({
    antialias: false, alpha: true, premultipliedAlpha: true, preserveDrawingBuffer: true,
  });
  renderer.setPixelRatio(1);
  renderer.setSize(cams[0].w, cams[0].h);
  renderer.setClearColor(new THREE.Color().setRGB(bg[0], bg[1], bg[2], THREE.SRGBColorSpace), bg[3]);
  document.body.appendChild(renderer.domElement);

  const scene = new THREE.Scene();
  const spark = new SparkRenderer({ renderer, ...json("spark") });
  scene.add(spark);
  const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 1000);
  scene.add(camera);
  const mesh = new SplatMesh({ url: q.get("asset"), ...json("mesh") });
  scene.add(mesh);
  await mesh.initialized;
  const tLoaded = performance.now();
  const gl = renderer.getContext();

  for (let i = 0; i < cams.length; i++) {
    const c = cams[i];
    const tCam = performance.now();
    renderer.setSize(c.w, c.h);
    camera.fov = c.fovy;
    camera.aspect = c.w / c.h;
    camera.near = c.near ?? 0.01;
    camera.far = c.far ?? 1000;
    camera.updateProjectionMatrix();
    camera.position.fromArray(c.pos);
    camera.quaternion.fromArray(c.quat);
    camera.updateMatrixWorld(true);
    // Spark sorts in a worker, asynchronously: drive update + render until a sort for this very
    // view has finished and nothing is pending, twice in a row, then draw the frame we read
    let settled = 0;
    let frames = 0;
    for (; frames < 200 && settled < 2; frames++) {
      await spark.update({ scene, camera });
      renderer.render(scene, camera);
      await nextFrame();
      settled = !spark.sorting && !spark.sortDirty && spark.activeSplats > 0 ? settled + 1 : 0;
    }
    renderer.setRenderTarget(null);
    renderer.render(scene, camera);
    const pixels = new Uint8Array(c.w * c.h * 4);
    gl.readPixels(0, 0, c.w, c.h, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
    const info = {
      numSplats: (mesh.packedSplats ?? mesh.extSplats)?.numSplats ?? null, activeSplats: spark.activeSplats,
      frames, settled: settled >= 2, loadMs: tLoaded - t0, cameraMs: performance.now() - tCam,
      premultipliedAlpha: spark.premultipliedAlpha, version: gl.getParameter(gl.VERSION),
    };
    await post(pixels, info, i);
  }
  window.auto3rResult = { frames: cams.length, totalMs: performance.now() - t0 };
  document.title = "ready";
}

main().catch((error) => window.auto3rFail(String(error && error.stack ? error.stack : error)));
