// A capture's page: the 3-D player of its motion.glb with the markers coloured by origin
// code, the timeline, QC, provenance, derived versions and files.
"use strict";
(function () {
  const { el, text, table, flat, link, bytes, decode } = window.MocapPage;
  const D = window.MOCAP_CAPTURE;
  const hook = { ready: false, errors: [], captureId: D.capture_id };
  window.__mocap = hook;
  function fail(message) {
    hook.errors.push(message);
    const p = document.getElementById("player-message");
    p.hidden = false;
    p.textContent = message;
    console.error(message);
  }

  // -- facts, QC, provenance, versions, files ------------------------------------------
  const row = D.row || {};
  document.getElementById("back").setAttribute("href", D.catalogue_href);
  document.getElementById("facts").textContent = [row.performer, row.piece, row.capture_date, row.marker_set,
    row.status, row.qc_verdict ? "QC " + row.qc_verdict : null].filter(Boolean).join(" · ");

  const colours = new Map(D.legend.map((l) => [l.code, l.colour]));
  const names = new Map(D.legend.map((l) => [l.code, l.name]));
  const colourOf = (code) => colours.get(code) || D.unknown_colour;

  function mm(v) { return v === null || v === undefined ? "" : v.toFixed(2) + " mm"; }
  function pct(v) { return v === null || v === undefined ? "" : (100 * v).toFixed(2) + " %"; }
  (function qc() {
    const box = document.getElementById("qc");
    const verdictKeys = Object.keys(row).filter((k) => k.startsWith("qc_"));
    if (verdictKeys.length) {
      box.append(table(["catalog", "value"], verdictKeys.map((k) => [k, k === "qc_verdict"
        ? el("span", { class: "verdict-" + row[k] }, text(row[k])) : text(row[k])])));
    } else {
      box.append(el("p", { class: "note" }, "The catalog records no QC verdict for this capture."));
    }
    const q = D.qc_numbers;
    if (q) {
      const lf = q.longest_fill || {};
      box.append(table(["measure", "value"], [
        ["frames", `${q.frames} at ${q.rate_hz} Hz (${(q.duration_s || 0).toFixed(2)} s)`],
        ["markers", q.markers],
        ["measured samples", pct(q.share_measured)],
        ["filled samples", pct(q.share_filled)],
        ["missing samples (left unfilled)", pct(q.share_missing)],
        ["longest fill", lf.frames ? `${lf.frames} frames (${lf.seconds.toFixed(3)} s), ${lf.marker} from frame ${lf.start_frame}` : "none"],
        ["marker RMS, median / max", `${mm(q.marker_rms_median_mm)} / ${mm(q.marker_rms_max_mm)}`],
        ["bone-length deviation, max", mm(q.bone_length_deviation_max_mm)],
        ["hip displacement peak, left / right", (q.hip_displacement_peak_mm || []).map(mm).join(" / ")],
        ["samples per origin", Object.entries(q.samples_per_origin).map(([k, v]) => `${k}: ${v}`).join("; ")],
      ]));
    }
    const v = D.validation || {};
    if (v.status) {
      box.append(el("p", {}, `validation: ${v.status}; ${(v.errors || []).length} errors, ${(v.warnings || []).length} warnings`));
      for (const w of [...(v.errors || []), ...(v.warnings || [])]) box.append(el("p", { class: "note" }, text(w.message || w)));
    }
    const latest = D.versions[D.versions.length - 1];
    if (latest && latest.qc_href) box.append(el("p", {}, link(latest.qc_href, "the QC page of the latest version (qc.html)")));
  })();

  function chainTable(chain, stages) {
    return table(["stage", "version", "parameters", "note"], chain.map((s) => [
      s.stage, s.algorithm_version, el("pre", {}, flat(s.parameters || {}, "").join("\n") || "(none)"),
      text(((stages || {})[s.stage] || {}).note)]));
  }
  (function provenance() {
    const p = D.provenance;
    const box = document.getElementById("provenance");
    box.append(table(null, [
      ["reader", text(p.reader)],
      ["original", link(p.original_href, text(p.original_file))],
      ["original sha256", el("code", {}, text(p.original_sha256))],
      ["source path", text(p.source_path)],
      ["role", text(p.role)],
      ["static capture", text(p.static_capture_id)],
      ["marker set", text(p.markerset && p.markerset.name ? `${p.markerset.name} (sha256 ${p.markerset.sha256})` : p.markerset)],
      ["session", el("details", {}, el("summary", {}, text((p.session || {}).session_id || "description")),
        el("pre", {}, JSON.stringify(p.session || {}, null, 1)))],
      ["latest derived version", text(p.latest_version)],
    ]));
    box.append(el("h3", {}, "Stages of the latest version"));
    box.append(chainTable(p.chain, p.stages));
  })();
  (function versions() {
    const box = document.getElementById("versions");
    D.versions.slice().reverse().forEach((v) => {
      box.append(el("h3", { id: "version-" + v.version_key }, `${v.version_key} (${text(v.created_utc)})`));
      box.append(el("p", { class: "note" }, v.chain.map((s) => `${s.stage}@${s.algorithm_version}`).join(" > "),
        v.qc_href ? " · " : null, v.qc_href ? link(v.qc_href, "QC page") : null));
      if (v.changes === null) {
        box.append(el("p", {}, "The first derived version."));
      } else if (!v.changes.length) {
        box.append(el("p", {}, "Same stage versions and parameters as the version before."));
      } else {
        const rows = [];
        for (const c of v.changes) {
          if (c.version) rows.push([c.stage, "version", text(c.version[0]), text(c.version[1])]);
          for (const q of c.parameters) rows.push([c.stage, q.name, text(q.old), text(q.new)]);
        }
        box.append(el("p", {}, "What changed from the version before:"));
        const t = table(["stage", "what", "before", "after"], rows);
        t.classList.add("changed");
        box.append(t);
      }
    });
  })();
  (function files() {
    const box = document.getElementById("files");
    const own = D.package_files.filter((f) => !f.name.startsWith("data/derived/"));
    box.append(el("h3", {}, "Original and bag"));
    box.append(table(["file", "size"], own.map((f) => [link(f.href, f.name), bytes(f.bytes)])));
    D.versions.slice().reverse().forEach((v) => {
      box.append(el("h3", {}, `Derived version ${v.version_key}`));
      box.append(table(["file", "size"], v.files.map((f) => [link(f.href, f.name), bytes(f.bytes)])));
    });
  })();
  (function legend() {
    const box = document.getElementById("legend");
    for (const l of D.legend) {
      box.append(el("span", { "data-code": l.code }, el("span", { class: "swatch", style: "background:" + l.colour }),
        `${l.code} ${l.name}` + (l.code === 255 ? " (not drawn in the player)" : "")));
    }
  })();

  // -- marker data ---------------------------------------------------------------------
  const M = D.markers;
  const nPoints = M ? M.labels.length : 0;
  const positions = M ? (M.positions.encoding === "int16"
    ? new Int16Array(decode(M.positions.data).buffer) : new Float32Array(decode(M.positions.data).buffer)) : null;
  const origin = M ? decode(M.origin) : null;
  const labelIndex = new Map(M ? M.labels.map((l, i) => [l, i]) : []);
  function labPosition(frame, p) {
    const i = (frame * nPoints + p) * 3;
    const raw = [positions[i], positions[i + 1], positions[i + 2]];
    if (M.positions.encoding === "int16" && raw[0] === M.positions.missing) return null;
    if (raw.some((x) => Number.isNaN(x))) return null;
    return raw.map((x) => x * M.positions.scale);
  }

  // -- the player -----------------------------------------------------------------------
  const state = { frame: 0, playing: false, speed: 1, time: 0, nFrames: M ? M.n_frames : 1, rate: M ? M.rate : 1 };
  const slider = document.getElementById("slider");
  const frameLabel = document.getElementById("frame-label");
  const playButton = document.getElementById("play");
  let setFrame = () => {};

  if (!window.MOCAP_THREE) { fail("three.js bundle not loaded"); return; }
  const { THREE, GLTFLoader, OrbitControls } = window.MOCAP_THREE;
  const canvas = document.getElementById("view");
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  } catch (e) { fail("WebGL is not available: " + e.message); return; }
  const scene = new THREE.Scene();
  scene.background = new THREE.Color("#1d2329");
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(3, 6, 4);
  scene.add(sun);
  scene.add(new THREE.GridHelper(10, 20, 0x667788, 0x3a4550));
  const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 200);
  camera.position.set(3.2, 1.8, 3.2);
  const controls = new OrbitControls(camera, canvas);
  controls.target.set(0, 1, 0);
  controls.enableDamping = true;

  function resize() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    drawTimeline();
  }

  // Markers from markers.parquet, one instance each, in the glTF's frame.
  let markerMesh = null;
  // Lab -> glTF axes; the glTF's own (asset extras) replaces this default, which is the
  // glTF export's (tasks/export_bvh.py LAB_TO_Y_UP), used for captures with markers only.
  let labToExport = [[1, 0, 0], [0, 0, 1], [0, -1, 0]];
  const toExport = (v) => labToExport.map((r) => r[0] * v[0] + r[1] * v[1] + r[2] * v[2]);
  const toLab = (v) => [0, 1, 2].map((j) => labToExport[0][j] * v[0] + labToExport[1][j] * v[1] + labToExport[2][j] * v[2]);
  const joints = new Map();
  let mixer = null, action = null, skin = [];
  const hiddenMatrix = new THREE.Matrix4().makeScale(0, 0, 0);
  const matrix = new THREE.Matrix4();
  const colour = new THREE.Color();

  function showMarkers(frame) {
    if (!markerMesh) return;
    const missing = [];
    for (let p = 0; p < nPoints; p++) {
      const code = origin[frame * nPoints + p];
      const lab = labPosition(frame, p);
      if (code === 255 || lab === null) {
        markerMesh.setMatrixAt(p, hiddenMatrix);
        missing.push(M.labels[p]);
      } else {
        const e = toExport(lab);
        matrix.makeTranslation(e[0], e[1], e[2]);
        markerMesh.setMatrixAt(p, matrix);
      }
      markerMesh.setColorAt(p, colour.set(colourOf(code)));
    }
    markerMesh.instanceMatrix.needsUpdate = true;
    markerMesh.instanceColor.needsUpdate = true;
    document.getElementById("missing-now").textContent = missing.length
      ? `missing at this frame (not drawn): ${missing.join(", ")}` : "no marker missing at this frame";
  }

  setFrame = function (f) {
    const frame = Math.max(0, Math.min(state.nFrames - 1, Math.round(f)));
    state.frame = frame;
    if (action) {
      // Time of keyframe `frame`; a zero-length update evaluates the clip there exactly.
      action.time = frame / state.rate;
      mixer.update(0);
    }
    scene.updateMatrixWorld(true);
    showMarkers(frame);
    slider.value = String(frame);
    const c3d = M ? frame + M.first_frame : frame;
    frameLabel.textContent = `frame ${frame} / ${state.nFrames - 1} (C3D ${c3d}, ${(frame / state.rate).toFixed(3)} s)`;
    drawTimeline();
  };

  function play(on) {
    state.playing = on;
    playButton.textContent = on ? "pause" : "play";
    state.time = state.frame / state.rate;
  }
  playButton.addEventListener("click", () => play(!state.playing));
  document.getElementById("speed").addEventListener("change", (e) => { state.speed = Number(e.target.value); });
  slider.addEventListener("input", () => { play(false); setFrame(Number(slider.value)); });
  document.getElementById("show-skeleton").addEventListener("change", (e) => { for (const s of skin) s.visible = e.target.checked; });
  document.getElementById("recentre").addEventListener("click", () => frameView(state.frame));
  document.getElementById("orbit").addEventListener("change", (e) => { controls.autoRotate = e.target.checked; });
  document.getElementById("show-markers").addEventListener("change", (e) => { if (markerMesh) markerMesh.visible = e.target.checked; });

  let last = performance.now();
  function tick(now) {
    const dt = Math.min((now - last) / 1000, 0.25);
    last = now;
    if (state.playing) {
      state.time = (state.time + dt * state.speed) % (state.nFrames / state.rate);
      const f = Math.floor(state.time * state.rate);
      if (f !== state.frame) setFrame(f);
    }
    controls.update();
    renderer.render(scene, camera);
    requestAnimationFrame(tick);
  }

  // The scene once the glTF is parsed; gltf null for a capture with markers only.
  function start(gltf) {
    if (gltf) {
      const extras = (gltf.asset && gltf.asset.extras) || {};
      if (Array.isArray(extras.lab_to_export)) labToExport = extras.lab_to_export;
      if (extras.rate) state.rate = Number(extras.rate);
      const json = gltf.parser.json;
      gltf.scene.traverse((o) => {
        const a = gltf.parser.associations.get(o);
        if (!a || a.nodes === undefined) return;
        const name = json.nodes[a.nodes].name || "";
        // The markers are drawn from markers.parquet, coloured by origin code.
        if (name.startsWith("marker:")) o.visible = false;
        else if (o.isSkinnedMesh || o.isMesh || json.nodes[a.nodes].mesh !== undefined) skin.push(o);
        else joints.set(name, o);
      });
      scene.add(gltf.scene);
      if (gltf.animations.length) {
        mixer = new THREE.AnimationMixer(gltf.scene);
        action = mixer.clipAction(gltf.animations[0]);
        action.play();
        if (!M) state.nFrames = Math.round(gltf.animations[0].duration * state.rate) + 1;
      }
    }
    if (M) {
      markerMesh = new THREE.InstancedMesh(new THREE.SphereGeometry(0.014, 10, 8),
        new THREE.MeshBasicMaterial(), nPoints);
      markerMesh.frustumCulled = false;
      scene.add(markerMesh);
    }
    slider.max = String(state.nFrames - 1);
    setFrame(0);
    frameView(0);
    hook.ready = true;
  }
  // Aim the camera at the body at `frame`: the box of its joints and drawn markers, each
  // axis trimmed to the 5th-95th percentile so that a stray point does not widen it.
  function frameView(frame) {
    const points = [...joints.values()].map((o) => o.getWorldPosition(new THREE.Vector3()));
    for (let p = 0; p < nPoints; p++) {
      const lab = labPosition(frame, p);
      if (lab === null || origin[frame * nPoints + p] === 255) continue;
      points.push(new THREE.Vector3(...toExport(lab)));
    }
    if (!points.length) return;
    const trimmed = (axis) => {
      const v = points.map((q) => q[axis]).sort((a, b) => a - b);
      return [v[Math.floor(0.05 * (v.length - 1))], v[Math.ceil(0.95 * (v.length - 1))]];
    };
    const [x, y, z] = ["x", "y", "z"].map(trimmed);
    const centre = new THREE.Vector3((x[0] + x[1]) / 2, (y[0] + y[1]) / 2, (z[0] + z[1]) / 2);
    const radius = Math.max(0.5 * Math.hypot(x[1] - x[0], y[1] - y[0], z[1] - z[0]), 0.3);
    const distance = 1.15 * radius / Math.sin((camera.fov * Math.PI) / 360);
    const direction = new THREE.Vector3(1, 0.3, 1).normalize();
    controls.target.copy(centre);
    camera.position.copy(centre).addScaledVector(direction, distance);
    camera.far = Math.max(200, 4 * distance);
    camera.updateProjectionMatrix();
  }

  // Test and scripting hook: positions in the lab frame, metres.
  Object.assign(hook, {
    nFrames: () => state.nFrames,
    frame: () => state.frame,
    playing: () => state.playing,
    setFrame: (f) => { play(false); setFrame(f); return state.frame; },
    play: () => play(true),
    pause: () => play(false),
    jointNames: () => [...joints.keys()],
    jointPosition(name, frame) {
      const node = joints.get(name);
      if (!node) throw new Error("no joint " + name);
      hook.setFrame(frame);
      const p = node.getWorldPosition(new THREE.Vector3());
      return toLab([p.x, p.y, p.z]);
    },
    markerOrigin(label, frame) { return origin[frame * nPoints + labelIndex.get(label)]; },
    markerColour(label, frame) {
      const p = labelIndex.get(label);
      if (p === undefined) throw new Error("no marker " + label);
      hook.setFrame(frame);
      markerMesh.getMatrixAt(p, matrix);
      const scale = new THREE.Vector3().setFromMatrixScale(matrix);
      if (scale.x === 0) return null;
      markerMesh.getColorAt(p, colour);
      return "#" + colour.getHexString();
    },
    // The colour drawn on screen at a marker's centre, with the skeleton hidden so that
    // no bone covers it; null when the marker is not drawn or lies outside the view.
    markerPixel(label, frame) {
      const p = labelIndex.get(label);
      if (p === undefined) throw new Error("no marker " + label);
      hook.setFrame(frame);
      const lab = labPosition(frame, p);
      if (lab === null || origin[frame * nPoints + p] === 255) return null;
      const e = toExport(lab);
      const ndc = new THREE.Vector3(e[0], e[1], e[2]).project(camera);
      if (Math.abs(ndc.x) > 1 || Math.abs(ndc.y) > 1 || ndc.z > 1) return null;
      const shown = skin.map((o) => o.visible);
      for (const o of skin) o.visible = false;
      renderer.render(scene, camera);
      const gl = renderer.getContext();
      const x = Math.round((ndc.x + 1) / 2 * gl.drawingBufferWidth);
      const y = Math.round((ndc.y + 1) / 2 * gl.drawingBufferHeight);
      const px = new Uint8Array(4);
      gl.readPixels(x, y, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
      skin.forEach((o, i) => { o.visible = shown[i]; });
      renderer.render(scene, camera);
      return "#" + [px[0], px[1], px[2]].map((v) => v.toString(16).padStart(2, "0")).join("");
    },
  });

  // -- timeline: gap map and hip displacement, current frame marked -------------------
  const timeline = document.getElementById("timeline");
  const LEFT = 110;
  let gapImage = null;
  if (D.gap_map && D.gap_map.columns > 0 && D.gap_map.rows > 0) {
    const g = D.gap_map, codes = decode(g.codes);
    gapImage = document.createElement("canvas");
    gapImage.width = g.columns;
    gapImage.height = g.rows;
    const ctx = gapImage.getContext("2d");
    const img = ctx.createImageData(g.columns, g.rows);
    for (let c = 0; c < g.columns; c++) {
      for (let r = 0; r < g.rows; r++) {
        const hex = colourOf(codes[c * g.rows + r]);
        const i = (r * g.columns + c) * 4;
        img.data[i] = parseInt(hex.slice(1, 3), 16);
        img.data[i + 1] = parseInt(hex.slice(3, 5), 16);
        img.data[i + 2] = parseInt(hex.slice(5, 7), 16);
        img.data[i + 3] = 255;
      }
    }
    ctx.putImageData(img, 0, 0);
  }
  function drawTimeline() {
    const dpr = window.devicePixelRatio || 1;
    const w = timeline.clientWidth, h = timeline.clientHeight;
    if (!w) return;
    timeline.width = Math.round(w * dpr);
    timeline.height = Math.round(h * dpr);
    const ctx = timeline.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = "#1c2329";
    const mapTop = 4, mapH = 110, curveTop = mapTop + mapH + 10, curveH = h - curveTop - 16;
    const x = (frame) => LEFT + (w - LEFT - 8) * (state.nFrames > 1 ? frame / (state.nFrames - 1) : 0);
    ctx.fillText("gap map", 4, mapTop + 12);
    ctx.fillText(`${nPoints} markers`, 4, mapTop + 26);
    if (gapImage) {
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(gapImage, LEFT, mapTop, w - LEFT - 8, mapH);
    }
    const s = D.series || {};
    const sides = [["hip_left_mm", "#1f77b4", "left"], ["hip_right_mm", "#d62728", "right"]].filter(([k]) => s[k]);
    const values = sides.flatMap(([k]) => s[k].filter((v) => v !== null));
    const top = values.length ? Math.max(...values, 0.1) : 1;
    ctx.fillStyle = "#1c2329";
    ctx.fillText("hip displacement", 4, curveTop + 10);
    if (sides.length) ctx.fillText(`0 – ${top.toFixed(1)} mm`, 4, curveTop + 24);
    sides.forEach(([k, c, side], n) => {
      ctx.fillStyle = c;
      ctx.fillText(side, 4 + n * 40, curveTop + 38);
      ctx.strokeStyle = c;
      ctx.lineWidth = 1;
      ctx.beginPath();
      let pen = false;
      s[k].forEach((v, f) => {
        if (v === null) { pen = false; return; }
        const y = curveTop + curveH - (curveH * v) / top;
        if (pen) ctx.lineTo(x(f), y); else ctx.moveTo(x(f), y);
        pen = true;
      });
      ctx.stroke();
    });
    if (!sides.length) ctx.fillText("no hip displacement in this version", LEFT, curveTop + 24);
    ctx.strokeStyle = "#8a96a0";
    ctx.strokeRect(LEFT, curveTop, w - LEFT - 8, curveH);
    ctx.fillStyle = "#46525c";
    ctx.fillText("0 s", LEFT, h - 3);
    const end = `${((state.nFrames - 1) / state.rate).toFixed(2)} s`;
    ctx.fillText(end, w - 8 - ctx.measureText(end).width, h - 3);
    ctx.strokeStyle = "#000";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x(state.frame), 0);
    ctx.lineTo(x(state.frame), h - 14);
    ctx.stroke();
  }
  function seek(event) {
    const r = timeline.getBoundingClientRect();
    const t = (event.clientX - r.left - LEFT) / (r.width - LEFT - 8);
    if (t < 0 || t > 1) return;
    play(false);
    setFrame(t * (state.nFrames - 1));
  }
  timeline.addEventListener("pointerdown", (e) => { seek(e); timeline.setPointerCapture(e.pointerId); });
  timeline.addEventListener("pointermove", (e) => { if (e.buttons) seek(e); });

  window.addEventListener("resize", resize);
  resize();
  if (D.has_glb && window.MOCAP_GLB) {
    new GLTFLoader().parse(decode(window.MOCAP_GLB).buffer, "", start, (e) => fail("motion.glb: " + e.message));
  } else if (M) {
    document.getElementById("skeleton-note").textContent =
      "No skeleton was solved for this capture (no motion.glb): the player shows its markers only.";
    start(null);
  } else {
    fail("This capture has neither motion.glb nor markers.parquet: nothing to play.");
  }
  requestAnimationFrame(tick);
})();
