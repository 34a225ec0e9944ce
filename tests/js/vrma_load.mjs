// A .vrma through three-vrm-animation: loadVrma(url) reads it with VRMAnimationLoaderPlugin
// and returns what the plugin found (gltf.userData.vrmAnimations[0]: the humanoid tracks,
// times and values as arrays). poseVrm(vrmUrl, vrmaUrl, times) loads a VRM avatar with
// three-vrm, makes the clip for it (createVRMAnimationClip), and returns, at each time, the
// avatar's raw humanoid bones' world positions.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { VRMLoaderPlugin } from "@pixiv/three-vrm";
import {
  VRMAnimationLoaderPlugin,
  VRMLookAtQuaternionProxy,
  createVRMAnimationClip,
} from "@pixiv/three-vrm-animation";

async function vrmAnimation(url) {
  const loader = new GLTFLoader();
  loader.register((parser) => new VRMAnimationLoaderPlugin(parser));
  const gltf = await loader.loadAsync(url);
  const animations = gltf.userData.vrmAnimations;
  if (!animations || animations.length === 0) throw new Error(`${url}: no VRM animation`);
  return { animations, animation: animations[0] };
}

const tracks = (map) =>
  Object.fromEntries([...map].map(([bone, t]) => [bone, { times: [...t.times], values: [...t.values] }]));

export async function loadVrma(url) {
  const { animations, animation } = await vrmAnimation(url);
  return {
    count: animations.length,
    duration: animation.duration,
    restHipsPosition: animation.restHipsPosition.toArray(),
    translation: tracks(animation.humanoidTracks.translation),
    rotation: tracks(animation.humanoidTracks.rotation),
    expressions: animation.expressionTracks.preset.size + animation.expressionTracks.custom.size,
    lookAt: animation.lookAtTrack !== null,
  };
}

export async function poseVrm(vrmUrl, vrmaUrl, times) {
  const loader = new GLTFLoader();
  loader.register((parser) => new VRMLoaderPlugin(parser));
  const vrm = (await loader.loadAsync(vrmUrl)).userData.vrm;
  if (!vrm) throw new Error(`${vrmUrl}: not a VRM`);
  if (vrm.lookAt) {
    const proxy = new VRMLookAtQuaternionProxy(vrm.lookAt); // as three-vrm's examples do
    proxy.name = "VRMLookAtQuaternionProxy";
    vrm.scene.add(proxy);
  }
  const { animation } = await vrmAnimation(vrmaUrl);
  const clip = createVRMAnimationClip(animation, vrm);
  const mixer = new THREE.AnimationMixer(vrm.scene);
  mixer.clipAction(clip).play();
  const names = Object.keys(vrm.humanoid.humanBones);
  return {
    meta: vrm.meta.metaVersion,
    tracks: clip.tracks.length,
    poses: times.map((t) => {
      mixer.setTime(t);
      vrm.update(0); // normalised bones → the avatar's own
      vrm.scene.updateMatrixWorld(true);
      return Object.fromEntries(
        names.map((n) => [n, vrm.humanoid.getRawBoneNode(n).getWorldPosition(new THREE.Vector3()).toArray()]),
      );
    }),
  };
}
