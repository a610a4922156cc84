// The colour editor's live preview (WebGL2, three.js): the fitted model's homogeneous part f_hom = chi f_CT
// (DESIGN.md eqs. 1-4) on a sphere and on a curved panel under the project's sunny sky (carpaint/render/envmap.py's
// sunny_sky, in closed form here: a blue-to-white sky gradient, a grey ground and a sun carrying 8 times the
// sky's irradiance), updating as the designer drags. The flakes are not drawn (no preview level of the
// compressed flake BTF yet): this is the fitted model alone.
//
// The colour table goes to the GPU as a data texture: resampled on a regular (theta_h, theta_d) grid (bilinear
// for a half-diff table, the nearest measured point for a scattered one; weights computed once, so a drag only
// re-sums them). The sun lights every term; the sky lights the diffuse term through 64 directions (a Fibonacci
// sphere, each carrying its solid angle) and each gloss lobe through 32 directions drawn from its Beckmann
// distribution (a fixed Fibonacci lattice, so the image is smooth and the same frame to frame); the camera orbits (drag, wheel), the environment turns (a slider). Frames are drawn on demand
// (a change, a camera move), not in a loop. The view "the offline preview's sphere" puts the camera, sphere and
// image size of carpaint/render/scene.py's "sphere" scene, so the two can be compared (tests/web/
// test_colour_editor.py does, against carpaint.render.integrator's image of the same view).

import type { Brdf, ColourTable } from "../plots/model";
import { h } from "../dom";

const GRID_H = 48;  // theta_h samples over [0, pi/2]
const GRID_D = 24;  // theta_d samples over [0, pi/2]
const SKY_SAMPLES = 64;
const LOBE_SAMPLES = 32;  // sky directions per gloss lobe, importance-sampled
const MAX_LOBES = 3;
const WIDTH = 480;
const HEIGHT = 300;
const SUN_ELEVATION_DEG = 35;
const SUN_AZIMUTH_DEG = 200;
const SUN_TO_SKY = 8;
// The offline renderer's "sphere" scene (carpaint/render/scene.py) in three.js's frame: a 5 cm sphere at the origin
// seen from (0, -0.3, 0.12) m with a 24-degree field, 128 x 128 pixels; the material page's previews show it.
const OFFLINE_SPHERE = { radius: 0.05, camera: [0, 0.12, 0.3] as const, fovDeg: 24, size: 128 };

export interface LivePreview {
  element: HTMLElement;
  setTable(table: ColourTable): void;
  dispose(): void;
}

type Vec3 = [number, number, number];

/** The sunny sky's radiance in a direction (y up, as three.js has it; envmap.py has z up). */
function skyRadiance([, up]: Vec3): Vec3 {
  if (up <= 0) return [0.072, 0.066, 0.06];
  const t = (1 - Math.min(up, 1)) ** 3;
  const zenith: Vec3 = [0.25, 0.45, 1.0];
  const horizon: Vec3 = [0.85, 0.9, 1.0];
  return [0, 1, 2].map((c) => 0.6 * ((1 - t) * zenith[c] + t * horizon[c])) as Vec3;
}

/** Light directions and what each carries (radiance times solid angle; the sun's irradiance), turned by `turnRad`
 * about the vertical. */
export function lights(turnRad: number): { directions: Vec3[]; weights: Vec3[] } {
  const directions: Vec3[] = [];
  const weights: Vec3[] = [];
  const golden = Math.PI * (3 - Math.sqrt(5));
  let skyIrradiance = 0;
  for (let i = 0; i < SKY_SAMPLES; i++) {
    const y = 1 - (2 * (i + 0.5)) / SKY_SAMPLES;
    const r = Math.sqrt(1 - y * y);
    const phi = golden * i + turnRad;
    const d: Vec3 = [r * Math.cos(phi), y, r * Math.sin(phi)];
    const radiance = skyRadiance(d);
    directions.push(d);
    weights.push(radiance.map((v) => v * (4 * Math.PI / SKY_SAMPLES)) as Vec3);
    if (y > 0) skyIrradiance += (0.2126 * radiance[0] + 0.7152 * radiance[1] + 0.0722 * radiance[2]) * y
      * (4 * Math.PI / SKY_SAMPLES);
  }
  const elevation = SUN_ELEVATION_DEG * Math.PI / 180;
  const azimuth = SUN_AZIMUTH_DEG * Math.PI / 180 + turnRad;
  // carpaint's frame (z up) in three.js's (y up): (x, y, z) -> (x, z, -y)
  directions.push([Math.cos(elevation) * Math.cos(azimuth), Math.sin(elevation), -Math.cos(elevation) * Math.sin(azimuth)]);
  const colour: Vec3 = [1.0, 0.95, 0.88];
  const luminance = 0.2126 * colour[0] + 0.7152 * colour[1] + 0.0722 * colour[2];
  // the sun's irradiance on a surface facing it: SUN_TO_SKY times the sky's on a horizontal one
  weights.push(colour.map((c) => c / luminance * SUN_TO_SKY * skyIrradiance / Math.sin(elevation)) as Vec3);
  return { directions, weights };
}

interface Resampler {
  /** The table's entries (flattened as chiPoints lists them) on the regular grid, RGBA, mean 1 per texel. */
  grid(entries: number[][]): Float32Array;
}

function hat(nodes: number[], x: number): [number, number] {
  const clamped = Math.min(Math.max(x, nodes[0]), nodes[nodes.length - 1]);
  let i = 0;
  while (i < nodes.length - 2 && nodes[i + 1] <= clamped) i++;
  return [i, (clamped - nodes[i]) / (nodes[i + 1] - nodes[i])];
}

function resampler(table: ColourTable): Resampler {
  const texels = GRID_H * GRID_D;
  const index: number[][] = [];  // per texel: entry indices
  const weight: number[][] = [];
  for (let i = 0; i < GRID_H; i++) {
    const th = (Math.PI / 2) * i / (GRID_H - 1);
    for (let j = 0; j < GRID_D; j++) {
      const td = (Math.PI / 2) * j / (GRID_D - 1);
      if (table.kind === "half-diff") {
        const width = table.theta_d_nodes_rad.length;
        const [a, u] = hat(table.theta_h_nodes_rad, th);
        const [b, v] = hat(table.theta_d_nodes_rad, td);
        index.push([a * width + b, a * width + b + 1, (a + 1) * width + b, (a + 1) * width + b + 1]);
        weight.push([(1 - u) * (1 - v), (1 - u) * v, u * (1 - v), u * v]);
      } else {
        let best = 0;
        let bestDistance = Infinity;
        table.points_rad.forEach((p, k) => {
          const d = (p[0] - th) ** 2 + (p[1] - td) ** 2;
          if (d < bestDistance) [best, bestDistance] = [k, d];
        });
        index.push([best]);
        weight.push([1]);
      }
    }
  }
  return {
    grid(entries) {
      const out = new Float32Array(4 * texels);
      for (let t = 0; t < texels; t++) {
        let r = 0, g = 0, b = 0;
        index[t].forEach((k, n) => {
          r += weight[t][n] * entries[k][0];
          g += weight[t][n] * entries[k][1];
          b += weight[t][n] * entries[k][2];
        });
        const mean = (r + g + b) / 3 || 1;
        out.set([r / mean, g / mean, b / mean, 1], 4 * t);
      }
      return out;
    },
  };
}

function entriesOf(table: ColourTable): number[][] {
  return table.kind === "half-diff" ? table.chi.flat() : table.chi;
}

// skyRadiance above, in GLSL (the sky is the same at every azimuth: only the sun turns)
const SKY_GLSL = /* glsl */ `
vec3 skyRadiance(vec3 d) {
  if (d.y <= 0.0) return vec3(0.072, 0.066, 0.06);
  float t = pow(1.0 - min(d.y, 1.0), 3.0);
  return 0.6 * mix(vec3(0.25, 0.45, 1.0), vec3(0.85, 0.9, 1.0), t);
}`;

const VERTEX = /* glsl */ `
out vec3 vNormal;
out vec3 vWorld;
void main() {
  vec4 world = modelMatrix * vec4(position, 1.0);
  vWorld = world.xyz;
  vNormal = normalize(mat3(modelMatrix) * normal);
  gl_Position = projectionMatrix * viewMatrix * world;
}`;

const FRAGMENT = /* glsl */ `
precision highp float;
#define LIGHTS ${SKY_SAMPLES + 1}
#define LOBE_SAMPLES ${LOBE_SAMPLES}
#define PI 3.14159265358979
uniform sampler2D chiTex;
uniform float kd;
uniform vec3 lobes[${MAX_LOBES}];
uniform int lobeCount;
uniform vec3 lightDir[LIGHTS];
uniform vec3 lightWeight[LIGHTS];
uniform float exposure;
in vec3 vNormal;
in vec3 vWorld;
out vec4 outColor;

vec3 chiAt(float thetaH, float thetaD) {
  vec2 p = clamp(vec2(thetaD, thetaH) / (0.5 * PI), 0.0, 1.0) * vec2(${GRID_D - 1}.0, ${GRID_H - 1}.0);
  ivec2 i = ivec2(min(floor(p), vec2(${GRID_D - 2}.0, ${GRID_H - 2}.0)));
  vec2 f = p - vec2(i);
  vec3 a = mix(texelFetch(chiTex, i, 0).rgb, texelFetch(chiTex, i + ivec2(1, 0), 0).rgb, f.x);
  vec3 b = mix(texelFetch(chiTex, i + ivec2(0, 1), 0).rgb, texelFetch(chiTex, i + ivec2(1, 1), 0).rgb, f.x);
  return mix(a, b, f.y);
}

${SKY_GLSL}

// One lobe's f_CT term (1/sr) and chi at (wi, wo); 0 below the surface.
vec3 lobeTerm(vec3 n, vec3 wi, vec3 wo, float cosO, vec3 lobe, bool diffuse, bool specular) {
  float cosI = dot(n, wi);
  if (cosI <= 0.0) return vec3(0.0);
  vec3 hv = normalize(wi + wo);
  float cosH = clamp(dot(n, hv), 1e-6, 1.0);
  float oDotH = clamp(dot(wo, hv), 1e-6, 1.0);
  float f = diffuse ? kd / PI : 0.0;
  if (specular) {
    float tan2H = (1.0 - cosH * cosH) / (cosH * cosH);
    float g = min(1.0, min(2.0 * cosH * cosO / oDotH, 2.0 * cosH * cosI / oDotH));
    float m = lobe.y;
    float d = exp(-tan2H / (m * m)) / (m * m * cosH * cosH * cosH * cosH);
    f += lobe.x * d * (lobe.z + (1.0 - lobe.z) * pow(1.0 - oDotH, 5.0)) * g / (PI * cosI * cosO);
  }
  return f * cosI * chiAt(acos(cosH), acos(clamp(dot(wi, hv), -1.0, 1.0)));
}

vec3 encode(vec3 linear) {
  vec3 c = clamp(linear, 0.0, 1.0);
  return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}

void main() {
  vec3 n = normalize(vNormal);
  vec3 wo = normalize(cameraPosition - vWorld);
  float cosO = dot(n, wo);
  if (cosO <= 0.0) { n = -n; cosO = -cosO; }
  cosO = max(cosO, 1e-4);
  vec3 radiance = vec3(0.0);
  // the sun: every term
  vec3 sun = lightDir[LIGHTS - 1];
  radiance += lobeTerm(n, sun, wo, cosO, vec3(0.0, 1.0, 0.0), true, false) * lightWeight[LIGHTS - 1];
  for (int l = 0; l < ${MAX_LOBES}; l++) {
    if (l >= lobeCount) break;
    radiance += lobeTerm(n, sun, wo, cosO, lobes[l], false, true) * lightWeight[LIGHTS - 1];
  }
  // the sky, diffuse part: a Fibonacci sphere of directions, each carrying its solid angle
  for (int k = 0; k < LIGHTS - 1; k++) {
    radiance += lobeTerm(n, lightDir[k], wo, cosO, vec3(0.0, 1.0, 0.0), true, false) * lightWeight[k];
  }
  // the sky, each lobe: directions drawn from its Beckmann distribution of h (a fixed Fibonacci lattice), weighted
  // by f cos / pdf, pdf(wi) = D cos(theta_h) / (pi 4 wo.h) [PBRT4 9.6]
  vec3 t = normalize(abs(n.x) < 0.9 ? cross(n, vec3(1.0, 0.0, 0.0)) : cross(n, vec3(0.0, 1.0, 0.0)));
  vec3 b = cross(n, t);
  for (int l = 0; l < ${MAX_LOBES}; l++) {
    if (l >= lobeCount) break;
    float m = lobes[l].y;
    for (int s = 0; s < LOBE_SAMPLES; s++) {
      float u1 = (float(s) + 0.5) / float(LOBE_SAMPLES);
      float u2 = fract(float(s) * 0.6180339887);  // a Fibonacci lattice with u1
      float tan2 = -m * m * log(1.0 - u1 * 0.999);
      float cosH = 1.0 / sqrt(1.0 + tan2);
      float sinH = sqrt(1.0 - cosH * cosH);
      float phi = 2.0 * PI * u2;
      vec3 hv = normalize(sinH * cos(phi) * t + sinH * sin(phi) * b + cosH * n);
      float oDotH = dot(wo, hv);
      if (oDotH <= 0.0) continue;
      vec3 wi = 2.0 * oDotH * hv - wo;
      if (dot(n, wi) <= 0.0) continue;
      float d = exp(-tan2 / (m * m)) / (m * m * cosH * cosH * cosH * cosH);
      float pdf = d * cosH / (PI * 4.0 * oDotH);
      radiance += lobeTerm(n, wi, wo, cosO, lobes[l], false, true) * skyRadiance(wi) / (pdf * float(LOBE_SAMPLES));
    }
  }
  outColor = vec4(encode(exposure * radiance), 1.0);
}`;

const SKY_FRAGMENT = /* glsl */ `
precision highp float;
in vec3 vWorld;
out vec4 outColor;
${SKY_GLSL}
void main() {
  vec3 d = normalize(vWorld - cameraPosition);
  outColor = vec4(pow(clamp(skyRadiance(d), 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}`;

/** The preview: its element at once (a canvas, or a note where WebGL2 is missing), three.js loaded on demand. */
export function livePreview({ brdf, onError }: { brdf: Brdf; onError: (text: string) => void }): LivePreview {
  const canvas = h("canvas", { id: "preview-canvas", width: WIDTH, height: HEIGHT,
    "aria-label": "live preview: the paint on a sphere and a curved panel under a sunny sky; drag to orbit" });
  const turn = h("input", { id: "env-turn", type: "range", min: 0, max: 360, step: 5, value: 0,
                            "aria-label": "turn the environment (degrees)" });
  const exposure = h("input", { id: "exposure", type: "number", min: 0.05, max: 50, step: 0.05, value: 1,
                                "aria-label": "exposure (a factor on the radiance)" });
  const view = h("select", { id: "preview-view", "aria-label": "view" },
    h("option", { value: "orbit" }, "sphere and panel (orbit)"),
    h("option", { value: "offline-sphere" }, "the offline preview's sphere (same camera)"));
  const status = h("p", { id: "preview-status", class: "hint", role: "status" }, "Loading the preview...");
  const element = h("div", { class: "live-preview" }, canvas,
    h("label", { class: "inline" }, "Turn the environment ", turn),
    h("div", { class: "filters" }, h("label", { class: "inline" }, "View ", view),
      h("label", { class: "inline" }, "Exposure ", exposure)), status);
  let pending: ColourTable | null = null;
  let apply: ((table: ColourTable) => void) | null = null;
  let dispose = () => {};
  const gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: true });
  if (!gl) {
    status.textContent = "";
    onError("No live preview: this browser gives no WebGL2.");
    return { element, setTable: () => {}, dispose };
  }
  void (async () => {
    const THREE = await import("three");
    const { OrbitControls } = await import("three/addons/controls/OrbitControls.js");
    const renderer = new THREE.WebGLRenderer({ canvas, context: gl, antialias: true });
    renderer.setPixelRatio(1);
    renderer.setSize(WIDTH, HEIGHT, false);
    const scene = new THREE.Scene();
    const camera = new THREE.PerspectiveCamera(35, WIDTH / HEIGHT, 0.1, 100);
    camera.position.set(0, 1.4, 6.2);
    const texture = new THREE.DataTexture(new Float32Array(4 * GRID_H * GRID_D), GRID_D, GRID_H, THREE.RGBAFormat,
                                          THREE.FloatType);
    texture.minFilter = THREE.NearestFilter;
    texture.magFilter = THREE.NearestFilter;
    const lobes = brdf.lobes.slice(0, MAX_LOBES).map((l) => new THREE.Vector3(l.ks, l.m, l.F0));
    while (lobes.length < MAX_LOBES) lobes.push(new THREE.Vector3(0, 1, 0));
    const initial = lights(0);
    const uniforms = {
      chiTex: { value: texture }, kd: { value: brdf.kd }, lobes: { value: lobes },
      lobeCount: { value: Math.min(brdf.lobes.length, MAX_LOBES) },
      lightDir: { value: initial.directions.map((d) => new THREE.Vector3(...d)) },
      lightWeight: { value: initial.weights.map((w) => new THREE.Vector3(...w)) },
      exposure: { value: 1.0 },
    };
    const paint = new THREE.ShaderMaterial({ glslVersion: THREE.GLSL3, uniforms, vertexShader: VERTEX,
                                             fragmentShader: FRAGMENT });
    const sphere = new THREE.Mesh(new THREE.SphereGeometry(1, 96, 64), paint);
    sphere.position.set(-1.25, 0, 0);
    // a panel bent like a car's door: a quarter of a cylinder of radius 2.4, 1.8 high, facing the camera
    const panel = new THREE.Mesh(new THREE.CylinderGeometry(2.4, 2.4, 1.8, 64, 1, true, -Math.PI / 5, 2 * Math.PI / 5),
                                 paint);
    panel.position.set(1.3, 0, -2.2);
    panel.rotation.set(0.25, 0, 0);
    const sky = new THREE.Mesh(new THREE.SphereGeometry(40, 32, 16), new THREE.ShaderMaterial({
      glslVersion: THREE.GLSL3, side: THREE.BackSide, vertexShader: VERTEX,
      fragmentShader: SKY_FRAGMENT }));
    scene.add(sky, sphere, panel);
    const controls = new OrbitControls(camera, canvas);
    controls.target.set(0, 0, -0.4);
    controls.update();
    const draw = () => {
      renderer.render(scene, camera);
      canvas.dataset.frames = String(Number(canvas.dataset.frames ?? 0) + 1);
    };
    controls.addEventListener("change", draw);
    exposure.addEventListener("input", () => {
      const value = Number(exposure.value);
      if (Number.isFinite(value) && value > 0) {
        uniforms.exposure.value = value;
        draw();
      }
    });
    view.addEventListener("change", () => {
      const offline = view.value === "offline-sphere";
      canvas.dataset.view = view.value;
      panel.visible = !offline;
      controls.enabled = !offline;
      if (offline) {
        sphere.position.set(0, 0, 0);
        sphere.scale.setScalar(OFFLINE_SPHERE.radius);
        renderer.setSize(OFFLINE_SPHERE.size, OFFLINE_SPHERE.size, false);
        camera.aspect = 1;
        camera.fov = OFFLINE_SPHERE.fovDeg;  // horizontal = vertical for a square image
        camera.near = 0.01;
        camera.position.set(...OFFLINE_SPHERE.camera);
        camera.lookAt(0, 0, 0);
      } else {
        sphere.position.set(-1.25, 0, 0);
        sphere.scale.setScalar(1);
        renderer.setSize(WIDTH, HEIGHT, false);
        camera.aspect = WIDTH / HEIGHT;
        camera.fov = 35;
        camera.near = 0.1;
        camera.position.set(0, 1.4, 6.2);
        controls.target.set(0, 0, -0.4);
        controls.update();
      }
      camera.updateProjectionMatrix();
      draw();
    });
    turn.addEventListener("input", () => {
      const next = lights(Number(turn.value) * Math.PI / 180);
      next.directions.forEach((d, i) => uniforms.lightDir.value[i].set(...d));
      next.weights.forEach((w, i) => uniforms.lightWeight.value[i].set(...w));
      draw();
    });
    let sampler: Resampler | null = null;
    let kind = "";
    apply = (table) => {
      if (!sampler || kind !== table.kind) {
        sampler = resampler(table);
        kind = table.kind;
      }
      texture.image.data = sampler.grid(entriesOf(table));
      texture.needsUpdate = true;
      draw();
    };
    dispose = () => {
      controls.dispose();
      paint.dispose();
      texture.dispose();
      renderer.dispose();
    };
    status.textContent = "Drag to orbit, wheel to zoom. The fitted model alone (no flakes yet).";
    if (pending) apply(pending);
  })().catch((error) => {
    status.textContent = "";
    onError(`No live preview: ${(error as Error).message}`);
  });
  return {
    element,
    setTable(table) {
      if (apply) apply(table);
      else pending = table;
    },
    dispose: () => dispose(),
  };
}
