// three.js poses an exported .glb: GLTFLoader parses it, an AnimationMixer plays its first clip, and for each time
// given the skinned positions of the mesh's vertices (SkinnedMesh.applyBoneTransform) are printed as JSON.
import { readFileSync } from "node:fs";
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

globalThis.self ??= globalThis; // GLTFLoader reads self.URL

const [path, ...times] = process.argv.slice(2);
const bytes = readFileSync(path);
const buffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);
console.error = () => {}; // node has no image decoder: the texture is left out, the geometry is what is checked
const gltf = await new Promise((resolve, reject) => new GLTFLoader().parse(buffer, "", resolve, reject));
let mesh = null;
gltf.scene.traverse((o) => { if (o.isSkinnedMesh) mesh = o; });
if (!mesh) throw new Error("no skinned mesh in " + path);
const mixer = new THREE.AnimationMixer(gltf.scene);
const action = mixer.clipAction(gltf.animations[0]);
action.setLoop(THREE.LoopOnce, 1);
action.clampWhenFinished = true; // the clip's last key at its end time, not the first again
action.play();
const position = mesh.geometry.attributes.position;
const frames = [];
for (const t of times.map(Number)) {
  mixer.setTime(t);
  gltf.scene.updateMatrixWorld(true);
  const v = new THREE.Vector3();
  const out = [];
  for (let i = 0; i < position.count; i++) {
    v.fromBufferAttribute(position, i);
    mesh.applyBoneTransform(i, v);
    v.applyMatrix4(mesh.matrixWorld);
    out.push([v.x, v.y]);
  }
  frames.push(out);
}
console.log(JSON.stringify({ frames, bones: mesh.skeleton.bones.length, clip: gltf.animations[0].name }));
