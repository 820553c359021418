// The head: a glb from POST /v1/animate (the default head or the caller's avatar, with one clip driving its morph
// targets), rendered with soft studio lighting and played at whatever time the <audio> element is at.
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { bakeOcclusion } from './occlusion';

/** One blendshape's keys in the clip: what the mixer interpolates between. */
export interface Curve {
  name: string;
  times: Float32Array;
  values: Float32Array;
}

const SKIN_MATERIALS = /skin|face|head|body/i;

function parseGlb(data: ArrayBuffer): Promise<{ scene: THREE.Group; animations: THREE.AnimationClip[] }> {
  return new Promise((resolve, reject) => new GLTFLoader().parse(data, '', resolve, reject));
}

/** Skin-like physical material: soft sheen, almost no clearcoat, mid roughness; keeps the source's maps and colours. */
function skinMaterial(source: THREE.MeshStandardMaterial, isSkin: boolean): THREE.MeshPhysicalMaterial {
  const material = new THREE.MeshPhysicalMaterial({
    name: source.name,
    color: source.color,
    map: source.map,
    normalMap: source.normalMap,
    vertexColors: source.vertexColors,
    transparent: source.transparent,
    opacity: source.opacity,
    side: source.side,
    roughness: isSkin ? 0.6 : source.roughness,
    metalness: isSkin ? 0 : source.metalness,
    sheen: isSkin ? 0.35 : 0,
    sheenRoughness: 0.7,
    sheenColor: new THREE.Color(0.9, 0.55, 0.5),
    clearcoat: isSkin ? 0.06 : 0,
    clearcoatRoughness: 0.5,
  });
  return material;
}

export class Viewer {
  readonly renderer: THREE.WebGLRenderer;
  readonly scene = new THREE.Scene();
  readonly camera = new THREE.PerspectiveCamera(22, 1, 0.01, 50);
  readonly controls: OrbitControls;
  mixer: THREE.AnimationMixer | null = null;
  clip: THREE.AnimationClip | null = null;
  private action: THREE.AnimationAction | null = null;
  model: THREE.Object3D | null = null;
  /** The mesh whose morph targets the test hook and the curves read: the one with jawOpen, else the first. */
  face: THREE.Mesh | null = null;

  constructor(private readonly container: HTMLElement) {
    this.renderer = new THREE.WebGLRenderer({ antialias: true, alpha: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.renderer.outputColorSpace = THREE.SRGBColorSpace;
    this.renderer.toneMapping = THREE.NeutralToneMapping; // keeps skin's hue, where ACES greys it
    this.renderer.toneMappingExposure = 0.95;
    container.appendChild(this.renderer.domElement);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = true;
    this.addLights();
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  private addLights(): void {
    this.scene.add(new THREE.HemisphereLight(0xfff4ea, 0x3a2a28, 1.1));
    const key = new THREE.DirectionalLight(0xfff0e0, 2.2);
    key.position.set(-1.2, 1.4, 2.0);
    const fill = new THREE.DirectionalLight(0xdde8ff, 0.7);
    fill.position.set(1.6, 0.3, 1.2);
    const rim = new THREE.DirectionalLight(0xffffff, 0.9);
    rim.position.set(0.4, 1.2, -2.0);
    this.scene.add(key, fill, rim);
  }

  private resize(): void {
    const { clientWidth: w, clientHeight: h } = this.container;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  /** Shows a glb with its first clip; the previous model goes away. */
  async load(data: ArrayBuffer): Promise<void> {
    const gltf = await parseGlb(data);
    this.unload();
    const meshes: THREE.Mesh[] = [];
    gltf.scene.traverse((object) => {
      const mesh = object as THREE.Mesh;
      if (!mesh.isMesh) return;
      meshes.push(mesh);
      const materials = Array.isArray(mesh.material) ? mesh.material : [mesh.material];
      const replaced = materials.map((m) =>
        m instanceof THREE.MeshStandardMaterial ? skinMaterial(m, SKIN_MATERIALS.test(m.name) || materials.length === 1) : m,
      );
      mesh.material = Array.isArray(mesh.material) ? replaced : replaced[0];
    });
    const morphed = meshes.filter((m) => m.morphTargetDictionary);
    this.face = morphed.find((m) => 'jawOpen' in m.morphTargetDictionary!) ?? morphed[0] ?? null;
    this.scene.add(gltf.scene);
    this.model = gltf.scene;
    // Cavities (the inner mouth, nostrils, eye sockets) darken: a glb carries no region colours, occlusion finds them.
    bakeOcclusion(this.renderer, gltf.scene);
    this.clip = gltf.animations[0] ?? null;
    if (this.clip) {
      this.mixer = new THREE.AnimationMixer(gltf.scene);
      this.action = this.mixer.clipAction(this.clip);
      this.action.setLoop(THREE.LoopOnce, 1);
      this.action.clampWhenFinished = true;
      this.action.play();
    }
    this.frame();
  }

  private unload(): void {
    if (!this.model) return;
    this.mixer?.stopAllAction();
    this.scene.remove(this.model);
    this.model.traverse((object) => {
      const mesh = object as THREE.Mesh;
      if (!mesh.isMesh) return;
      mesh.geometry.dispose();
      (Array.isArray(mesh.material) ? mesh.material : [mesh.material]).forEach((m) => m.dispose());
    });
    this.model = this.face = this.mixer = this.clip = this.action = null;
  }

  /** Points the camera at the face from the front, a little above, framed by its bounding box. */
  private frame(): void {
    if (!this.model) return;
    const box = new THREE.Box3().setFromObject(this.face ?? this.model);
    const size = box.getSize(new THREE.Vector3());
    const center = box.getCenter(new THREE.Vector3());
    const radius = Math.max(size.x, size.y) * 0.5;
    const distance = radius / Math.tan(THREE.MathUtils.degToRad(this.camera.fov / 2));
    this.camera.position.set(center.x + distance * 0.22, center.y + distance * 0.06, center.z + distance * 0.97);
    this.camera.near = distance / 50;
    this.camera.far = distance * 50;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(center);
    this.controls.update();
  }

  /** Poses the clip at `seconds` (the audio's currentTime), so picture and sound cannot drift apart. */
  setTime(seconds: number): void {
    if (!this.mixer || !this.action) return;
    // Reaching the end pauses a clamped LoopOnce action, and setTime never moves a paused one again: un-pause first.
    this.action.paused = false;
    this.action.enabled = true;
    this.mixer.setTime(Math.max(0, seconds));
  }

  render(): void {
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  /** The face's morph target influences by name, as rendered now. */
  morphInfluences(): Record<string, number> {
    const out: Record<string, number> = {};
    const face = this.face;
    if (!face?.morphTargetDictionary || !face.morphTargetInfluences) return out;
    for (const [name, index] of Object.entries(face.morphTargetDictionary)) out[name] = face.morphTargetInfluences[index];
    return out;
  }

  /** One blendshape's keys, read from the clip's sampler (no second request, no second inference). */
  curve(name: string): Curve | null {
    const face = this.face;
    const index = face?.morphTargetDictionary?.[name];
    if (!this.clip || !face || index === undefined) return null;
    const track = this.clip.tracks.find(
      (t) => t.name.endsWith('.morphTargetInfluences') && [face.name, face.uuid].includes(t.name.split('.')[0]),
    );
    if (!track) return null;
    const size = track.getValueSize();
    const values = new Float32Array(track.times.length);
    for (let k = 0; k < values.length; k++) values[k] = track.values[k * size + index];
    return { name, times: track.times as Float32Array, values };
  }
}
