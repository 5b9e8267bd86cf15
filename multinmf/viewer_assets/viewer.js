// The multinmf viewer: one mesh, its regions coloured, for one or several labelings.
//
// The page embeds the display copy (base64 float32 positions, uint32 triangles) and, per
// labeling, one region index per triangle plus each region's id, colour, face count and area
// (see multinmf/viewer.py). Every triangle gets its own three vertices, so that it can carry its
// region's colour; hidden regions are left out of the index buffer.
//
// window.multinmf is the page's own API, also used by the tests: pick(x, y), selectLabeling(i),
// setVisible(id, visible), region(id). The URL fragment sets the start state, e.g.
// #labeling=1&hide=0,3&pick=0.1,-0.2 (labeling index, hidden region ids, and a click 0.1 view
// heights right of the view's centre and 0.2 above it: the camera keeps its vertical field of
// view, so that spot shows the same point of the mesh at any window width or height).

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

// Share of a region's colour kept on faces seen edge-on; faces turned to the viewer show exactly
// their palette colour (a two-sided headlight).
const AMBIENT = 0.35;
// Pointer travel (CSS pixels) up to which a press and release is a click, not a drag.
const CLICK_SLOP = 4;
// Vertical field of view of the camera (degrees).
const FOV = 35;
const ARRAYS = { uint8: Uint8Array, uint16: Uint16Array, uint32: Uint32Array, float32: Float32Array };

const VERTEX_SHADER = `
attribute vec3 regionColor;
varying vec3 vColor;
varying vec3 vViewPosition;
void main() {
  vColor = regionColor;
  vec4 viewPosition = modelViewMatrix * vec4(position, 1.0);
  vViewPosition = viewPosition.xyz;
  gl_Position = projectionMatrix * viewPosition;
}`;

// The face normal from screen-space derivatives: flat shading, whatever the triangle's orientation.
const FRAGMENT_SHADER = `
uniform float ambient;
varying vec3 vColor;
varying vec3 vViewPosition;
void main() {
  vec3 normal = normalize(cross(dFdx(vViewPosition), dFdy(vViewPosition)));
  float facing = abs(dot(normal, normalize(-vViewPosition)));
  gl_FragColor = vec4(vColor * (ambient + (1.0 - ambient) * facing), 1.0);
}`;

async function decode(base64, dtype) {
  const response = await fetch("data:application/octet-stream;base64," + base64);
  return new ARRAYS[dtype](await response.arrayBuffer());
}

function hexBytes(hex) {
  return [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16));
}

function expandedPositions(positions, triangles) {
  const out = new Float32Array(triangles.length * 3);
  for (let corner = 0; corner < triangles.length; corner++) {
    const v = triangles[corner] * 3;
    out[3 * corner] = positions[v];
    out[3 * corner + 1] = positions[v + 1];
    out[3 * corner + 2] = positions[v + 2];
  }
  return out;
}

function formatArea(area, total) {
  return `${area.toPrecision(4)} (${(100 * area / total).toFixed(1)} %)`;
}

class Viewer {
  constructor(canvas, data, positions, triangles, labelings) {
    this.canvas = canvas;
    this.data = data;
    this.labelings = labelings;
    this.nTriangles = triangles.length / 3;
    this.hidden = labelings.map(() => new Set());
    this.current = 0;
    this.onSelect = () => {};  // called with the clicked region (or null); the panel shows it

    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    this.renderer.setClearColor(0xffffff);
    this.scene = new THREE.Scene();
    this.geometry = new THREE.BufferGeometry();
    this.geometry.setAttribute("position", new THREE.BufferAttribute(expandedPositions(positions, triangles), 3));
    this.colors = new THREE.BufferAttribute(new Uint8Array(triangles.length * 3), 3, true);
    this.geometry.setAttribute("regionColor", this.colors);
    this.index = new THREE.BufferAttribute(new Uint32Array(triangles.length), 1);
    this.geometry.setIndex(this.index);
    this.geometry.computeBoundingSphere();
    const material = new THREE.ShaderMaterial({
      vertexShader: VERTEX_SHADER, fragmentShader: FRAGMENT_SHADER,
      uniforms: { ambient: { value: AMBIENT } }, side: THREE.DoubleSide,
    });
    this.mesh = new THREE.Mesh(this.geometry, material);
    this.scene.add(this.mesh);

    this.camera = new THREE.PerspectiveCamera(FOV, 1, 0.01, 100);
    this.camera.up.fromArray(data.view.up);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener("change", () => this.render());
    this.raycaster = new THREE.Raycaster();
    this.resize();
    this.frame();
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.listenForClicks();
  }

  get labeling() {
    return this.labelings[this.current];
  }

  resize() {
    const { clientWidth: width, clientHeight: height } = this.canvas;
    if (width === 0 || height === 0) return;
    this.renderer.setSize(width, height, false);
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  // Look at the whole mesh from the front (data.view.front), the bounding sphere filling the view.
  frame() {
    const sphere = this.geometry.boundingSphere;
    const halfAngle = THREE.MathUtils.degToRad(FOV / 2);
    const fitting = Math.min(halfAngle, Math.atan(Math.tan(halfAngle) * this.camera.aspect));
    const distance = 1.05 * sphere.radius / Math.sin(fitting);
    const direction = new THREE.Vector3().fromArray(this.data.view.front).normalize();
    this.camera.position.copy(sphere.center).addScaledVector(direction, distance);
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(sphere.center);
    this.controls.update();
  }

  render() {
    this.renderer.render(this.scene, this.camera);
  }

  // The labeling's colours on every triangle, and its visible regions in the index buffer.
  paint() {
    const { labels, regions } = this.labeling;
    const palette = regions.colors.map(hexBytes);
    const colors = this.colors.array;
    for (let t = 0; t < this.nTriangles; t++) {
      const [r, g, b] = palette[labels[t]];
      for (let corner = 9 * t; corner < 9 * t + 9; corner += 3) {
        colors[corner] = r;
        colors[corner + 1] = g;
        colors[corner + 2] = b;
      }
    }
    this.colors.needsUpdate = true;
    this.updateVisibility();
  }

  updateVisibility() {
    const { labels, regions } = this.labeling;
    const hidden = this.hidden[this.current];
    const shown = regions.ids.map((id) => !hidden.has(id));
    const index = this.index.array;
    let count = 0;
    for (let t = 0; t < this.nTriangles; t++) {
      if (shown[labels[t]]) {
        index[count++] = 3 * t;
        index[count++] = 3 * t + 1;
        index[count++] = 3 * t + 2;
      }
    }
    this.geometry.setDrawRange(0, count);
    this.index.needsUpdate = true;
    this.render();
  }

  selectLabeling(i) {
    this.current = Math.max(0, Math.min(this.labelings.length - 1, Math.trunc(i) || 0));
    this.paint();
    return this.labeling.name;
  }

  setVisible(ids, visible) {
    const hidden = this.hidden[this.current];
    for (const id of ids) {
      if (visible) hidden.delete(id); else hidden.add(id);
    }
    this.updateVisibility();
  }

  // Statistics of the region with this id in the current labeling, or null.
  region(id) {
    const regions = this.labeling.regions;
    const i = regions.ids.indexOf(id);
    if (i < 0) return null;
    return { id, faces: regions.faces[i], area: regions.areas[i], color: regions.colors[i],
             visible: !this.hidden[this.current].has(id) };
  }

  // The region under the canvas point (x, y) (CSS pixels from the top left), or null.
  pick(x, y) {
    const pointer = new THREE.Vector2(2 * x / this.canvas.clientWidth - 1, 1 - 2 * y / this.canvas.clientHeight);
    this.raycaster.setFromCamera(pointer, this.camera);
    const hit = this.raycaster.intersectObject(this.mesh)[0];
    if (!hit) return null;
    const triangle = Math.floor(hit.face.a / 3);
    return this.region(this.labeling.regions.ids[this.labeling.labels[triangle]]);
  }

  listenForClicks() {
    let down = null;
    this.canvas.addEventListener("pointerdown", (event) => { down = [event.clientX, event.clientY]; });
    this.canvas.addEventListener("pointerup", (event) => {
      if (!down || Math.hypot(event.clientX - down[0], event.clientY - down[1]) > CLICK_SLOP) return;
      const box = this.canvas.getBoundingClientRect();
      this.onSelect(this.pick(event.clientX - box.left, event.clientY - box.top));
    });
  }
}

// The side panel: summary, labeling slider, region info and the legend with its checkboxes.
class Panel {
  constructor(viewer, data) {
    this.viewer = viewer;
    this.data = data;
    this.info = document.getElementById("info");
    this.legend = document.querySelector("#legend tbody");
    viewer.onSelect = (region) => this.show(region);
    const mesh = data.mesh;
    const copy = mesh.display_triangles < mesh.triangles
      ? `, shown as a display copy of ${mesh.display_triangles.toLocaleString("en")} triangles`
      : "";
    document.getElementById("summary").textContent = `${mesh.faces.toLocaleString("en")} faces${copy}`;
    this.setUpSlider();
    document.getElementById("show-all").addEventListener("click", () => this.setAll(true));
    document.getElementById("hide-all").addEventListener("click", () => this.setAll(false));
  }

  setUpSlider() {
    const slider = document.getElementById("labeling");
    slider.max = String(this.viewer.labelings.length - 1);
    document.getElementById("labelings").hidden = this.viewer.labelings.length < 2;
    slider.addEventListener("input", () => this.selectLabeling(Number(slider.value)));
  }

  selectLabeling(i) {
    const name = this.viewer.selectLabeling(i);
    document.getElementById("labeling").value = String(this.viewer.current);
    document.getElementById("labeling-name").textContent = name;
    this.fillLegend();
    this.show(null);
  }

  fillLegend() {
    const { regions } = this.viewer.labeling;
    const total = this.data.mesh.area;
    this.legend.replaceChildren(...regions.ids.map((id, i) => {
      const row = document.createElement("tr");
      row.dataset.region = String(id);
      const box = document.createElement("input");
      box.type = "checkbox";
      box.checked = !this.viewer.hidden[this.viewer.current].has(id);
      box.title = "show or hide this region";
      box.addEventListener("change", () => this.setVisible([id], box.checked));
      box.addEventListener("click", (event) => event.stopPropagation());
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = regions.colors[i];
      const cells = [box, swatch, String(id), regions.faces[i].toLocaleString("en"),
        `${(100 * regions.areas[i] / total).toFixed(1)} %`];
      row.replaceChildren(...cells.map((content) => {
        const cell = document.createElement("td");
        cell.append(content);
        return cell;
      }));
      row.addEventListener("click", () => this.show(this.viewer.region(id)));
      row.classList.toggle("off", !box.checked);
      return row;
    }));
  }

  setAll(visible) {
    this.setVisible(this.viewer.labeling.regions.ids, visible);
  }

  // Show or hide regions, ticking their legend rows (an unticked row has the class "off").
  setVisible(ids, visible) {
    this.viewer.setVisible(ids, visible);
    for (const id of ids) {
      const row = this.legend.querySelector(`tr[data-region="${id}"]`);
      if (!row) continue;
      row.querySelector("input").checked = visible;
      row.classList.toggle("off", !visible);
    }
  }

  show(region) {
    this.legend.querySelectorAll("tr.selected").forEach((row) => row.classList.remove("selected"));
    for (const key of ["region", "faces", "area"]) delete this.info.dataset[key];
    if (!region) {
      this.info.textContent = "Click a region to see its size.";
      return;
    }
    Object.assign(this.info.dataset, { region: region.id, faces: region.faces, area: region.area });
    this.info.textContent = `region ${region.id}: ${region.faces.toLocaleString("en")} faces, `
      + `area ${formatArea(region.area, this.data.mesh.area)}`;
    const row = this.legend.querySelector(`tr[data-region="${region.id}"]`);
    if (row) row.classList.add("selected");
  }
}

// The start state from the URL fragment (see the top of this file).
function applyFragment(viewer, panel) {
  const params = new URLSearchParams(window.location.hash.slice(1));
  panel.selectLabeling(Number(params.get("labeling") || 0));
  const hide = params.get("hide");
  if (hide) panel.setVisible(hide.split(",").map(Number), false);
  const pick = params.get("pick");
  if (pick) {
    const [dx, dy] = pick.split(",").map(Number);
    const { clientWidth: width, clientHeight: height } = viewer.canvas;
    panel.show(viewer.pick(width / 2 + dx * height, height / 2 + dy * height));
  }
}

async function main() {
  const data = JSON.parse(document.getElementById("multinmf-data").textContent);
  const positions = await decode(data.positions, "float32");
  const triangles = await decode(data.triangles, "uint32");
  const labelings = await Promise.all(data.labelings.map(async (labeling) => (
    { name: labeling.name, regions: labeling.regions, labels: await decode(labeling.labels, labeling.dtype) })));
  const viewer = new Viewer(document.getElementById("view"), data, positions, triangles, labelings);
  const panel = new Panel(viewer, data);
  applyFragment(viewer, panel);
  window.multinmf = {
    pick: (x, y) => viewer.pick(x, y),
    region: (id) => viewer.region(id),
    selectLabeling: (i) => panel.selectLabeling(i),
    setVisible: (id, visible) => panel.setVisible([id], visible),
  };
  viewer.render();
  document.documentElement.dataset.multinmf = "ready";
}

main().catch((error) => window.multinmfFail(error && error.message ? error.message : String(error)));
