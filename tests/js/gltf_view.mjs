// A GLB in three.js as a viewer shows it: GLTFLoader, every animation clip played by one
// AnimationMixer, rendered with WebGL. viewGltf(url) resolves once loaded and puts the view
// on window.xnectView: setTime(seconds) poses the clip at that time, renders one frame into
// the canvas #view and returns the skeletons' bone world positions (skin joint order).
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

export async function viewGltf(url, width = 640, height = 480) {
  const gltf = await new GLTFLoader().loadAsync(url);
  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setSize(width, height, false);
  renderer.domElement.id = "view";
  document.body.appendChild(renderer.domElement);

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x202020);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  sun.position.set(2, 6, 8);
  scene.add(sun);
  scene.add(gltf.scene);

  const meshes = [];
  gltf.scene.traverse((o) => {
    if (o.isSkinnedMesh) {
      o.frustumCulled = false; // the bounds three.js keeps are the first pose's
      meshes.push(o);
    }
  });
  const mixer = new THREE.AnimationMixer(gltf.scene);
  for (const clip of gltf.animations) mixer.clipAction(clip).play();

  // Frame the people: their hips' mean position halfway through the clip, seen from 6 m
  // in front (+Z, where the rest figure faces).
  const duration = Math.max(...gltf.animations.map((c) => c.duration));
  mixer.setTime(duration / 2);
  gltf.scene.updateMatrixWorld(true);
  const centre = new THREE.Vector3();
  for (const m of meshes) centre.add(m.skeleton.bones[0].getWorldPosition(new THREE.Vector3()));
  centre.divideScalar(Math.max(meshes.length, 1));
  const camera = new THREE.PerspectiveCamera(40, width / height, 0.1, 100);
  camera.position.set(centre.x, 1.3, centre.z + 6);
  camera.lookAt(centre.x, 0.9, centre.z);

  const setTime = (t) => {
    mixer.setTime(t);
    gltf.scene.updateMatrixWorld(true);
    renderer.render(scene, camera);
    return meshes.map((m) => ({
      name: m.name,
      bones: m.skeleton.bones.map((b) => b.getWorldPosition(new THREE.Vector3()).toArray()),
    }));
  };
  window.xnectView = { setTime };
  return {
    clips: gltf.animations.map((c) => ({ name: c.name, duration: c.duration, tracks: c.tracks.length })),
    meshes: meshes.map((m) => m.name),
    bones: meshes.map((m) => m.skeleton.bones.map((b) => b.name)),
  };
}
