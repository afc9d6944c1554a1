"""The report's skeleton player: plain JS on a <canvas>, reading the joint positions embedded as JSON.

Playback is driven by setInterval and performance.now() (not requestAnimationFrame), so headless
browsers with a virtual time budget play it too; #frame shows the current frame for tests.
"""

PLAYER_HTML = """
<div class="controls">
  <button id="play" type="button" title="play / pause (space)">pause</button>
  <label>sequence <select id="seq"></select></label>
  <label>devices <select id="combo"></select></label>
  <label>compare <select id="model"></select></label>
  <label>speed <select id="speed"><option>0.25</option><option>0.5</option><option selected>1</option><option>2</option><option>4</option></select></label>
  <label>view <select id="view"><option value="front">front</option><option value="side">side</option><option value="top">top</option></select></label>
  <input id="scrub" type="range" min="0" max="0" value="0" step="1">
  <span class="counter">frame <span id="frame">0</span> / <span id="frames">0</span> &middot; <span id="time">0.00</span> s &middot; <span id="kind"></span></span>
</div>
<canvas id="player" width="1320" height="440"></canvas>
<p class="note" id="player-note"></p>
"""

PLAYER_JS = r"""
(function () {
  "use strict";
  const D = JSON.parse(document.getElementById("player-data").textContent);
  const $ = (id) => document.getElementById(id);
  const canvas = $("player"), ctx = canvas.getContext("2d");
  const J = D.parents.length;
  // SMPL joints on the subject's left (+x): drawn blue; right: orange; spine and head: grey
  const LEFT = new Set([1, 4, 7, 10, 13, 16, 18, 20, 22]), RIGHT = new Set([2, 5, 8, 11, 14, 17, 19, 21, 23]);
  const S = {seq: 0, combo: null, model: null, pos: 0, playing: true, last: performance.now(), advanced: 0};

  function option(sel, value, text) {
    const o = document.createElement("option"); o.value = value; o.textContent = text; sel.appendChild(o);
  }
  D.sequences.forEach((s, i) => option($("seq"), i, s.name + " (" + s.combo + ")"));
  D.models.filter((m) => m !== D.float).forEach((m) => option($("model"), m, m));
  if (!$("model").options.length) option($("model"), D.float, D.float);
  S.model = $("model").value;

  function seq() { return D.sequences[S.seq]; }
  function fillCombos() {
    const sel = $("combo"); sel.innerHTML = "";
    Object.keys(seq().combos).forEach((c) => option(sel, c, c + ": " + seq().combos[c].sites.join(", ")));
    S.combo = sel.value;
    $("scrub").max = seq().frames - 1; $("frames").textContent = seq().frames;
    $("player-note").textContent = seq().gt ? "" : "this sequence has no ground truth (no gt_pose_aa / gt_tran)";
  }
  fillCombos();

  function joint(arr, f, j) { const k = (f * J + j) * 3; return [arr[k], arr[k + 1], arr[k + 2]]; }
  function project(p, cam, view) {   // orthographic; +x is the subject's left, y up, facing +z
    if (view === "side") return [-(p[2] - cam[2]), p[1]];   // seen from the subject's left
    if (view === "top") return [p[0] - cam[0], -(p[2] - cam[2])];
    return [p[0] - cam[0], p[1]];                            // seen from the front
  }
  function meanDist(a, b, f) {
    let s = 0;
    for (let j = 0; j < J; j++) { const p = joint(a, f, j), q = joint(b, f, j); s += Math.hypot(p[0] - q[0], p[1] - q[1], p[2] - q[2]); }
    return s / J / 10;   // mm -> cm
  }

  function drawFigure(x0, w, title, arr, f, cam, view, sub, colourful) {
    const h = canvas.height, scale = (h - 80) / 2000, ox = x0 + w / 2, floor = h - 50;
    const toScreen = (p) => { const q = project(p, cam, view); return view === "top" ? [ox + q[0] * scale, h / 2 + q[1] * scale] : [ox + q[0] * scale, floor - q[1] * scale]; };
    ctx.save(); ctx.beginPath(); ctx.rect(x0, 0, w, h); ctx.clip();
    ctx.fillStyle = "#fafafa"; ctx.fillRect(x0 + 4, 4, w - 8, h - 8);
    ctx.strokeStyle = "#ccc"; ctx.lineWidth = 1;
    const step = 500, span = w / scale / 2 + step, centre = view === "side" ? -cam[2] : cam[0];
    for (let g = Math.floor((centre - span) / step) * step; g < centre + span; g += step) {   // ground marks move with the body
      const sx = ox + (g - centre) * scale;
      ctx.beginPath();
      if (view === "top") { ctx.moveTo(sx, 20); ctx.lineTo(sx, h - 20); } else { ctx.moveTo(sx, floor); ctx.lineTo(sx, floor + 8); }
      ctx.stroke();
    }
    if (view !== "top") { ctx.strokeStyle = "#999"; ctx.beginPath(); ctx.moveTo(x0 + 8, floor); ctx.lineTo(x0 + w - 8, floor); ctx.stroke(); }
    if (arr) {
      ctx.lineWidth = 4; ctx.lineCap = "round";
      for (let j = 1; j < J; j++) {
        const a = toScreen(joint(arr, f, j)), b = toScreen(joint(arr, f, D.parents[j]));
        ctx.strokeStyle = !colourful ? "#555" : LEFT.has(j) ? "#0072B2" : RIGHT.has(j) ? "#D55E00" : "#666";
        ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
      }
      ctx.fillStyle = "#222";
      for (let j = 0; j < J; j++) { const a = toScreen(joint(arr, f, j)); ctx.beginPath(); ctx.arc(a[0], a[1], 2.5, 0, 6.3); ctx.fill(); }
    } else {
      ctx.fillStyle = "#888"; ctx.font = "14px sans-serif"; ctx.textAlign = "center"; ctx.fillText("not available", ox, h / 2);
    }
    ctx.fillStyle = "#111"; ctx.font = "bold 15px sans-serif"; ctx.textAlign = "left"; ctx.fillText(title, x0 + 14, 24);
    ctx.font = "13px sans-serif"; ctx.fillStyle = "#444"; ctx.fillText(sub, x0 + 14, 42);
    ctx.restore();
  }

  function draw() {
    const s = seq(), f = Math.min(Math.floor(S.pos), s.frames - 1), view = $("view").value;
    const models = s.combos[S.combo].models, fl = models[D.float], q = models[S.model] || null, gt = s.gt;
    const ref = gt || fl, root = joint(ref, f, 0), cam = [root[0], 0, root[2]];
    const w = canvas.width / 3;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    drawFigure(0, w, "float (" + D.float + ")", fl, f, cam, view,
               gt ? "vs truth (world): " + meanDist(fl, gt, f).toFixed(1) + " cm" : "", true);
    drawFigure(w, w, S.model, q, f, cam, view, q ? "vs float (world): " + meanDist(q, fl, f).toFixed(2) + " cm" : "", true);
    drawFigure(2 * w, w, "ground truth", gt, f, cam, view, gt ? "input frame " + s.frame_index[f] : "", false);
    $("frame").textContent = f; $("scrub").value = f; $("time").textContent = (f / D.fps).toFixed(2);
    $("kind").textContent = s.kinds[f] || "";
  }

  function tick() {
    const now = performance.now(), dt = (now - S.last) / 1000; S.last = now;
    if (S.playing) {
      const before = Math.floor(S.pos);
      S.pos = (S.pos + dt * D.fps * parseFloat($("speed").value)) % seq().frames;
      if (Math.floor(S.pos) !== before) { S.advanced++; canvas.dataset.advanced = S.advanced; }
    }
    draw();
  }
  function setPlaying(on) { S.playing = on; $("play").textContent = on ? "pause" : "play"; S.last = performance.now(); }
  $("play").addEventListener("click", () => setPlaying(!S.playing));
  document.addEventListener("keydown", (e) => { if (e.code === "Space" && e.target.tagName !== "SELECT") { e.preventDefault(); setPlaying(!S.playing); } });
  $("scrub").addEventListener("input", () => { setPlaying(false); S.pos = parseInt($("scrub").value, 10); draw(); });
  $("seq").addEventListener("change", () => { S.seq = parseInt($("seq").value, 10); S.pos = 0; fillCombos(); draw(); });
  $("combo").addEventListener("change", () => { S.combo = $("combo").value; draw(); });
  $("model").addEventListener("change", () => { S.model = $("model").value; draw(); });
  $("view").addEventListener("change", draw);
  draw();
  setInterval(tick, 1000 / 60);
})();
"""
