// Per-vertex ambient occlusion, baked once per model in its rest pose: the model's depth is rendered from many
// directions and each vertex counts the directions it is visible from. Deep cavities — the inner mouth above all —
// come out dark and stay dark as the jaw opens, on any avatar, without region colours in the file.
import * as THREE from 'three';

const DEPTH_MATERIAL = new THREE.ShaderMaterial({
  vertexShader: 'void main() { gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0); }',
  fragmentShader: 'void main() { gl_FragColor = vec4(gl_FragCoord.z, 0.0, 0.0, 1.0); }',
  side: THREE.DoubleSide,
});

/** `n` directions spread evenly over the sphere (a Fibonacci lattice). */
export function sphereDirections(n: number): THREE.Vector3[] {
  const golden = Math.PI * (3 - Math.sqrt(5));
  return Array.from({ length: n }, (_, i) => {
    const y = 1 - (2 * (i + 0.5)) / n;
    const r = Math.sqrt(1 - y * y);
    return new THREE.Vector3(Math.cos(golden * i) * r, y, Math.sin(golden * i) * r);
  });
}

/** Brightness from openness: open skin stays as it is, occluded cavities go towards a dark, reddish interior. */
function shade(open: number, out: THREE.Color): THREE.Color {
  const s = THREE.MathUtils.smoothstep(open, 0.12, 0.62);
  return out.setRGB(0.16 + 0.84 * s, 0.04 + 0.96 * s, 0.045 + 0.955 * s);
}

interface Sample {
  mesh: THREE.Mesh;
  positions: Float32Array; // world space, rest pose
  normals: Float32Array;
  seen: Float32Array; // sum of n·d over directions the vertex is visible from
  total: Float32Array; // sum of n·d over all directions in front of it
}

function samplesOf(root: THREE.Object3D): Sample[] {
  const samples: Sample[] = [];
  root.updateMatrixWorld(true);
  root.traverse((object) => {
    const mesh = object as THREE.Mesh;
    if (!mesh.isMesh || !mesh.geometry.getAttribute('position')) return;
    if (!mesh.geometry.getAttribute('normal')) mesh.geometry.computeVertexNormals();
    const pos = mesh.geometry.getAttribute('position');
    const nor = mesh.geometry.getAttribute('normal');
    const normalMatrix = new THREE.Matrix3().getNormalMatrix(mesh.matrixWorld);
    const positions = new Float32Array(pos.count * 3);
    const normals = new Float32Array(pos.count * 3);
    const v = new THREE.Vector3();
    for (let i = 0; i < pos.count; i++) {
      v.fromBufferAttribute(pos, i).applyMatrix4(mesh.matrixWorld).toArray(positions, i * 3);
      v.fromBufferAttribute(nor, i).applyMatrix3(normalMatrix).normalize().toArray(normals, i * 3);
    }
    samples.push({ mesh, positions, normals, seen: new Float32Array(pos.count), total: new Float32Array(pos.count) });
  });
  return samples;
}

/** Multiplies each mesh's vertex colours (white where it had none) by its baked openness. */
export function bakeOcclusion(renderer: THREE.WebGLRenderer, root: THREE.Object3D, directions = 48, size = 256): boolean {
  const samples = samplesOf(root);
  if (samples.length === 0) return false;
  const sphere = new THREE.Box3().setFromObject(root).getBoundingSphere(new THREE.Sphere());
  const r = sphere.radius;
  const target = new THREE.WebGLRenderTarget(size, size, { type: THREE.FloatType, depthBuffer: true });
  const camera = new THREE.OrthographicCamera(-r, r, r, -r, 0, 4 * r);
  const scene = new THREE.Scene();
  const parent = root.parent;
  scene.add(root);
  scene.overrideMaterial = DEPTH_MATERIAL;
  const depth = new Float32Array(size * size * 4);
  const bias = (0.012 * r) / (4 * r); // a little over a millimetre on a head: a surface never hides itself
  const p = new THREE.Vector3();
  const previousTarget = renderer.getRenderTarget();
  const previousClear = renderer.getClearAlpha();
  const previousColor = renderer.getClearColor(new THREE.Color());
  try {
    renderer.setClearColor(0xffffff, 1); // depth 1: nothing there
    for (const d of sphereDirections(directions)) {
      camera.position.copy(sphere.center).addScaledVector(d, 2 * r);
      camera.up.set(Math.abs(d.y) > 0.99 ? 1 : 0, Math.abs(d.y) > 0.99 ? 0 : 1, 0);
      camera.lookAt(sphere.center);
      camera.updateMatrixWorld();
      renderer.setRenderTarget(target);
      renderer.clear();
      renderer.render(scene, camera);
      renderer.readRenderTargetPixels(target, 0, 0, size, size, depth);
      for (const s of samples) {
        for (let i = 0; i < s.seen.length; i++) {
          const facing = s.normals[i * 3] * d.x + s.normals[i * 3 + 1] * d.y + s.normals[i * 3 + 2] * d.z;
          if (facing <= 0) continue;
          p.fromArray(s.positions, i * 3).project(camera); // NDC; z in [-1, 1] maps to depth (z + 1) / 2
          const x = Math.min(size - 1, Math.max(0, Math.floor(((p.x + 1) / 2) * size)));
          const y = Math.min(size - 1, Math.max(0, Math.floor(((p.y + 1) / 2) * size)));
          s.total[i] += facing;
          if ((p.z + 1) / 2 <= depth[(y * size + x) * 4] + bias) s.seen[i] += facing;
        }
      }
    }
  } finally {
    renderer.setRenderTarget(previousTarget);
    renderer.setClearColor(previousColor, previousClear);
    scene.overrideMaterial = null;
    if (parent) parent.add(root);
    else scene.remove(root);
    target.dispose();
  }
  const c = new THREE.Color();
  for (const s of samples) {
    const geometry = s.mesh.geometry;
    const old = geometry.getAttribute('color');
    const colors = new Float32Array(s.seen.length * 3);
    for (let i = 0; i < s.seen.length; i++) {
      shade(s.total[i] > 0 ? s.seen[i] / s.total[i] : 1, c);
      const base = old ? [old.getX(i), old.getY(i), old.getZ(i)] : [1, 1, 1];
      colors.set([c.r * base[0], c.g * base[1], c.b * base[2]], i * 3);
    }
    geometry.setAttribute('color', new THREE.BufferAttribute(colors, 3));
    const materials = Array.isArray(s.mesh.material) ? s.mesh.material : [s.mesh.material];
    materials.forEach((m) => {
      m.vertexColors = true;
      m.needsUpdate = true;
    });
  }
  return true;
}
