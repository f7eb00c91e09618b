// mi-lego's offline viewer (written next to the results by `mi-lego view DIR`).
// Data: window.MI_LEGO_VIEW from data.js (GLB heads as base64, EXR renders as float16 RGB).
// three.js: window.THREE from three.min.js (a classic-script bundle: file:// pages cannot load
// ES modules). One WebGL canvas behind the grid draws every cell through a scissor rectangle.
(function () {
  "use strict";
  const T = window.THREE;
  const D = window.MI_LEGO_VIEW;
  const api = { ready: false, error: null, heads: [], frames: 0 };
  window.miLego = api;

  function b64bytes(s) {
    const bin = atob(s);
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }
  function halfToFloat(h) {
    const s = (h & 0x8000) ? -1 : 1, e = (h >> 10) & 0x1f, f = h & 0x3ff;
    if (e === 0) return s * Math.pow(2, -14) * (f / 1024);
    if (e === 31) return f ? NaN : s * Infinity;
    return s * Math.pow(2, e - 15) * (1 + f / 1024);
  }
  function el(tag, attrs, parent) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "text") e.textContent = v; else e.setAttribute(k, v);
    }
    if (parent) parent.appendChild(e);
    return e;
  }

  // -- 3D heads ---------------------------------------------------------------------------
  const canvas = document.getElementById("gl");
  const renderer = new T.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setClearColor(0xffffff, 1);
  const grid = document.getElementById("grid");
  const cells = [];  // {el, scene, camera, controls, mesh, mixer, action, head}

  function makeScene() {
    const scene = new T.Scene();
    scene.background = new T.Color(0xeeeeee);
    scene.add(new T.HemisphereLight(0xffffff, 0x444444, 1.6));
    const key = new T.DirectionalLight(0xffffff, 2.2);
    key.position.set(1.5, 2.0, 3.0);
    scene.add(key);
    const fill = new T.DirectionalLight(0xffffff, 0.6);
    fill.position.set(-2.0, 0.5, 1.0);
    scene.add(fill);
    return scene;
  }

  function addCell(label, mesh, gltf, head) {
    const div = el("div", { class: "cell" }, grid);
    el("div", { class: "label", text: label }, div);
    const scene = makeScene();
    scene.add(mesh);
    const box = new T.Box3().setFromObject(mesh);
    const centre = box.getCenter(new T.Vector3());
    const r = box.getSize(new T.Vector3()).length() / 2;
    const camera = new T.PerspectiveCamera(30, 1, r / 100, r * 100);
    camera.position.set(centre.x, centre.y, centre.z + r * 3.2);
    const controls = new T.OrbitControls(camera, div);
    controls.target.copy(centre);
    controls.update();
    let mixer = null, action = null;
    if (gltf && gltf.animations && gltf.animations.length) {
      mixer = new T.AnimationMixer(mesh);
      action = mixer.clipAction(gltf.animations[0]);
    }
    const c = { el: div, scene, camera, controls, mesh, mixer, action, head };
    cells.push(c);
    return c;
  }

  function findMesh(root) {
    let m = null;
    root.traverse((o) => { if (!m && o.isMesh) m = o; });
    return m;
  }

  function parse(head) {
    return new Promise((resolve, reject) => {
      const bytes = b64bytes(head.glb);
      new T.GLTFLoader().parse(bytes.buffer, "", resolve, reject);
    });
  }

  // Style interpolation: a mesh whose morph targets are A's shapes, B's shapes and B - A;
  // influences (1 - a) w, a w and a give (1 - a) A(w) + a B(w) (a vertex-space blend).
  function blendMesh(A, B) {
    const gA = A.mesh.geometry, gB = B.mesh.geometry;
    const g = gA.clone();
    const pa = gA.attributes.position, pb = gB.attributes.position;
    const diff = new Float32Array(pa.count * 3);
    for (let i = 0; i < diff.length; i++) diff[i] = pb.array[i] - pa.array[i];
    g.morphAttributes.position = [...gA.morphAttributes.position, ...gB.morphAttributes.position,
      new T.BufferAttribute(diff, 3)];
    delete g.morphAttributes.normal;
    g.morphTargetsRelative = true;
    const m = new T.Mesh(g, A.mesh.material.clone());
    m.updateMorphTargets();
    return m;
  }

  const weights = {};
  let alpha = 0.5, blend = null;
  function applyWeights() {
    for (const c of cells) {
      if (c === blend) continue;
      const dict = c.mesh.morphTargetDictionary || {};
      for (const [name, w] of Object.entries(weights)) {
        if (name in dict) c.mesh.morphTargetInfluences[dict[name]] = w;
      }
    }
    if (blend) {
      const nA = blend.nA, nB = blend.nB, inf = blend.mesh.morphTargetInfluences;
      for (const [name, w] of Object.entries(weights)) {
        const ia = blend.dictA[name], ib = blend.dictB[name];
        if (ia !== undefined) inf[ia] = (1 - alpha) * w;
        if (ib !== undefined) inf[nA + ib] = alpha * w;
      }
      inf[nA + nB] = alpha;
    }
  }

  function sliders(names) {
    const box = document.getElementById("sliders");
    if (!names.length) { el("p", { text: "no blend shapes in these heads" }, box); return; }
    for (const name of names) {
      weights[name] = 0;
      const row = el("label", { class: "slider" }, box);
      el("span", { text: name }, row);
      const s = el("input", { type: "range", min: "0", max: "1", step: "0.01", value: "0", "data-shape": name,
        id: "shape-" + name }, row);
      const v = el("output", { text: "0.00" }, row);
      s.addEventListener("input", () => { weights[name] = parseFloat(s.value); v.textContent = weights[name].toFixed(2); applyWeights(); });
    }
    const reset = el("button", { type: "button", text: "reset" }, box);
    reset.addEventListener("click", () => {
      for (const s of box.querySelectorAll("input[type=range]")) { s.value = "0"; s.dispatchEvent(new Event("input")); }
    });
  }

  function playControls() {
    const anim = cells.filter((c) => c.action);
    if (!anim.length) return;
    const b = el("button", { type: "button", id: "play", text: "play clip" }, document.getElementById("sliders"));
    let playing = false;
    b.addEventListener("click", () => {
      playing = !playing;
      b.textContent = playing ? "stop clip" : "play clip";
      for (const c of anim) { if (playing) c.action.reset().play(); else { c.action.stop(); } }
      if (!playing) applyWeights();
    });
  }

  // -- EXR renders ------------------------------------------------------------------------
  function exrPanel() {
    const box = document.getElementById("exrs");
    if (!D.exrs.length) { box.style.display = "none"; return; }
    const ev = document.getElementById("exposure"), evv = document.getElementById("exposure-value");
    const imgs = D.exrs.map((x) => {
      const fig = el("figure", {}, box);
      const cv = el("canvas", { width: x.width, height: x.height, title: x.name }, fig);
      el("figcaption", { text: x.name }, fig);
      const raw = b64bytes(x.half);
      const h = new Uint16Array(raw.buffer, raw.byteOffset, raw.byteLength / 2);
      const f = new Float32Array(h.length);
      for (let i = 0; i < h.length; i++) f[i] = halfToFloat(h[i]);
      return { cv, f, x };
    });
    function srgb(v) { return v <= 0.0031308 ? 12.92 * v : 1.055 * Math.pow(v, 1 / 2.4) - 0.055; }
    function draw() {
      const k = Math.pow(2, parseFloat(ev.value));
      evv.textContent = (ev.value >= 0 ? "+" : "") + parseFloat(ev.value).toFixed(1) + " EV";
      for (const { cv, f, x } of imgs) {
        const ctx = cv.getContext("2d");
        const im = ctx.createImageData(x.width, x.height);
        for (let p = 0, q = 0; p < f.length; p += 3, q += 4) {
          for (let c = 0; c < 3; c++) {
            const v = f[p + c] * k;
            im.data[q + c] = Math.round(255 * srgb(Math.min(1, Math.max(0, isNaN(v) ? 0 : v))));
          }
          im.data[q + 3] = 255;
        }
        ctx.putImageData(im, 0, 0);
      }
    }
    ev.addEventListener("input", draw);
    draw();
  }

  // -- loop -------------------------------------------------------------------------------
  let last = performance.now();
  function render() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) renderer.setSize(w, h, false);
    renderer.setScissorTest(false);
    renderer.clear();
    renderer.setScissorTest(true);
    const now = performance.now(), dt = (now - last) / 1000;
    last = now;
    const top = canvas.getBoundingClientRect().top;
    for (const c of cells) {
      if (c.mixer && c.action && c.action.isRunning()) c.mixer.update(dt);
      const r = c.el.getBoundingClientRect();
      if (r.bottom < 0 || r.top > h || r.right < 0 || r.left > w) continue;
      const y = h - (r.bottom - top);
      renderer.setViewport(r.left, y, r.width, r.height);
      renderer.setScissor(r.left, y, r.width, r.height);
      c.camera.aspect = r.width / r.height;
      c.camera.updateProjectionMatrix();
      renderer.render(c.scene, c.camera);
    }
    api.frames++;
  }
  function loop() { render(); requestAnimationFrame(loop); }

  // Page coordinates (CSS px) of vertex `v` of cell `i` at the current weights.
  api.project = function (i, v) {
    const c = cells[i];
    const p = new T.Vector3();
    c.mesh.getVertexPosition(v, p);
    c.mesh.localToWorld(p);
    p.project(c.camera);
    const r = c.el.getBoundingClientRect();
    return { x: r.left + (p.x + 1) / 2 * r.width + window.scrollX, y: r.top + (1 - p.y) / 2 * r.height + window.scrollY };
  };
  api.render = render;

  async function main() {
    document.getElementById("title").textContent = D.title;
    const notes = document.getElementById("notes");
    for (const n of D.notes) el("li", { text: n }, notes);
    const loaded = [];
    for (const head of D.heads) {
      const gltf = await parse(head);
      const mesh = findMesh(gltf.scene);
      const c = addCell(head.label, gltf.scene, gltf, head);
      c.mesh = mesh;
      loaded.push(c);
      api.heads.push({ label: head.label, style: head.style, targets: Object.keys(mesh.morphTargetDictionary || {}).length });
    }
    // style interpolation between the first two heads of different styles, same topology
    const rigged = loaded.filter((c) => c.mesh.morphTargetDictionary);
    let A = null, B = null;
    for (const a of rigged) {
      for (const b of rigged) {
        if (!A && a !== b && a.head.style !== b.head.style && a.head.style && b.head.style &&
            a.mesh.geometry.attributes.position.count === b.mesh.geometry.attributes.position.count) { A = a; B = b; }
      }
    }
    if (A) {
      const m = blendMesh(A, B);
      const c = addCell(`blend ${A.head.style} / ${B.head.style}`, m, null, { style: "blend" });
      grid.insertBefore(c.el, grid.firstChild);
      blend = Object.assign(c, { dictA: A.mesh.morphTargetDictionary, dictB: B.mesh.morphTargetDictionary,
        nA: A.mesh.geometry.morphAttributes.position.length, nB: B.mesh.geometry.morphAttributes.position.length });
      const box = document.getElementById("blend");
      box.style.display = "";
      document.getElementById("blend-names").textContent = `${B.head.style} weight (0: ${A.head.style}, 1: ${B.head.style})`;
      const s = document.getElementById("alpha"), v = document.getElementById("alpha-value");
      s.addEventListener("input", () => { alpha = parseFloat(s.value); v.textContent = alpha.toFixed(2); applyWeights(); });
      api.blend = { a: A.head.style, b: B.head.style };
    }
    const names = [];
    for (const c of rigged) {
      const dict = c.mesh.morphTargetDictionary;
      const n = (c.head.blendshapes != null) ? c.head.blendshapes : Object.keys(dict).length;
      for (const [k, i] of Object.entries(dict)) if (i < n && !names.includes(k)) names.push(k);
    }
    sliders(names);
    playControls();
    applyWeights();
    exrPanel();
    loop();
    api.ready = true;
  }
  main().catch((e) => { api.error = String(e && e.stack || e); console.error("mi-lego viewer:", e); });
})();
