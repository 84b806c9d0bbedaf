// The project viewer's default lighting (viewer.mjs, and the likeness renders that must look as a
// consumer sees the avatar): a white hemisphere light over a grey ground and one white key light
// up, right and in front of the subject.
import * as THREE from 'three';

export const CLEAR_COLOUR = 0x202428;

export function addViewerLights(scene) {
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 2.0);
  sun.position.set(1, 2, 3);
  scene.add(sun);
  return scene;
}
