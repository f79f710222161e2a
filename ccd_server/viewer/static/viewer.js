// The live page of `ccd-server view --http`: one server-sent-events stream per layer, a canvas.
//
// The server sends (docs: ccd_server/viewer/web.py): `info` (area, display raster size, layers,
// whether clicks may act), `map` (whole raster or changed rectangles of the chosen layer, u8,
// base64), and the documents `robots`, `plans`, `sensors`, `obstacles`, `status`. The raster is
// kept in an offscreen canvas at display resolution; everything else is drawn over it in world
// metres (origin bottom-left, y up) on every animation frame that has something new.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const raster = document.createElement("canvas");
  const rctx = raster.getContext("2d");
  const LAYER_NAMES = { S: "safe", U: "unsafe", E: "empty", O: "occupied", A: "ambiguous", I: "indeterminate", truth: "ground truth" };

  const view = {
    layer: new URLSearchParams(location.search).get("layer") || "S",
    info: null, image: null, robots: [], plans: [], sensors: [], obstacles: [], status: null,
    mapVersion: null, events: {}, dirty: true, source: null, robotsAt: 0,
  };
  window.viewerDebug = view; // read by the browser test (tests/test_viewer_web_browser.py)

  // ---- colour maps: value 0..255 -> [r, g, b] ---------------------------------------------
  function ramp(stops) {
    const lut = new Uint8ClampedArray(256 * 3);
    for (let v = 0; v < 256; v++) {
      const t = v / 255 * (stops.length - 1);
      const i = Math.min(stops.length - 2, Math.floor(t));
      const f = t - i;
      for (let k = 0; k < 3; k++) lut[v * 3 + k] = stops[i][k] + (stops[i + 1][k] - stops[i][k]) * f;
    }
    return lut;
  }
  const SAFE = ramp([[150, 20, 30], [225, 160, 40], [40, 150, 70]]);
  const UNSAFE = ramp([[40, 150, 70], [225, 160, 40], [150, 20, 30]]);
  const MAGMA = ramp([[5, 5, 20], [80, 20, 110], [190, 55, 85], [250, 160, 70], [250, 250, 190]]);
  const TRUTH = ramp([[230, 230, 230], [20, 20, 20]]);
  const lutFor = (layer) => layer === "S" ? SAFE : layer === "U" ? UNSAFE : layer === "truth" ? TRUTH : MAGMA;

  function hue(id) { // FNV-1a, spread by the golden angle: node0 and node1 get distinct hues
    let h = 2166136261;
    for (const ch of String(id)) h = Math.imul(h ^ ch.charCodeAt(0), 16777619) >>> 0;
    return (h * 137.508) % 360;
  }
  // robots and their plans: violet to pink, never the map's red or green nor the obstacles' blue
  const robotHue = (id) => 265 + hue(id) % 70;

  // ---- the stream ---------------------------------------------------------------------------
  function connect() {
    if (view.source) view.source.close();
    view.image = null;
    const src = new EventSource(`events?layer=${encodeURIComponent(view.layer)}`);
    view.source = src;
    src.onopen = () => setConn(true);
    src.onerror = () => setConn(false);
    const on = (name, fn) => src.addEventListener(name, (ev) => {
      view.events[name] = (view.events[name] || 0) + 1;
      fn(JSON.parse(ev.data));
      view.dirty = true;
    });
    on("info", onInfo);
    on("map", onMap);
    on("robots", (d) => { view.robots = d.robots; view.robotsAt = performance.now(); fillRobots(); });
    on("plans", (d) => { view.plans = d.plans; fillRobots(); });
    on("sensors", (d) => { view.sensors = d.nodes; });
    on("obstacles", (d) => { view.obstacles = d.obstacles; });
    on("status", (d) => { view.status = d; fillStatus(); });
    on("ping", () => {});
    on("refused", (d) => { say(`the viewer refused this page: ${d.reason}`, true); src.close(); setConn(false); });
  }

  function setConn(live) {
    const el = $("conn");
    el.textContent = live ? "live" : "reconnecting";
    el.className = "conn " + (live ? "on" : "off");
  }

  function onInfo(info) {
    view.info = info;
    const nav = $("layers");
    nav.replaceChildren();
    for (const name of info.layers) {
      const b = document.createElement("button");
      b.textContent = name === "truth" ? "truth" : name;
      b.title = LAYER_NAMES[name] || name;
      b.className = name === view.layer ? "active" : "";
      b.onclick = () => { if (name !== view.layer) { view.layer = name; connect(); onInfo(view.info); } };
      nav.appendChild(b);
    }
    legend();
    if (!info.can_operate) say(`watching only: ${info.operate_reason}`, true);
  }

  function legend() {
    const lut = lutFor(view.layer);
    const stops = [0, 64, 128, 192, 255].map((v) => `rgb(${lut[v * 3]},${lut[v * 3 + 1]},${lut[v * 3 + 2]})`);
    $("legend-bar").style.background = `linear-gradient(90deg, ${stops.join(",")})`;
    $("legend-lo").textContent = `${LAYER_NAMES[view.layer] || view.layer} 0`;
    $("legend-hi").textContent = "1";
  }

  function onMap(m) {
    if (m.layer !== view.layer) return;
    if (m.full || !view.image || view.image.width !== m.cols || view.image.height !== m.rows) {
      raster.width = m.cols;
      raster.height = m.rows;
      view.image = rctx.createImageData(m.cols, m.rows);
    }
    const img = view.image, px = img.data, lut = lutFor(m.layer);
    for (const p of m.patches) {
      const [r0, r1, c0, c1] = p.rect, w = c1 - c0;
      const bin = atob(p.b64);
      for (let r = r0; r < r1; r++) {
        let o = (r * img.width + c0) * 4, s = (r - r0) * w;
        for (let c = 0; c < w; c++, o += 4, s++) {
          const v = bin.charCodeAt(s) * 3;
          px[o] = lut[v]; px[o + 1] = lut[v + 1]; px[o + 2] = lut[v + 2]; px[o + 3] = 255;
        }
      }
      rctx.putImageData(img, 0, 0, c0, r0, w, r1 - r0);
    }
    view.mapVersion = m.map_version;
  }

  // ---- drawing ------------------------------------------------------------------------------
  function fit() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    const area = view.info && view.info.area;
    const h = area ? Math.max(1, Math.round(w * area.height_m / area.width_m)) : w;
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; view.dirty = true; }
  }

  // world metres <-> canvas pixels (canvas.width wide); also used by the browser test
  view.worldToCanvas = (x, y) => {
    const a = view.info.area;
    return [x / a.width_m * canvas.width, (a.height_m - y) / a.height_m * canvas.height];
  };
  view.canvasToWorld = (px, py) => {
    const a = view.info.area;
    return [px / canvas.width * a.width_m, a.height_m - py / canvas.height * a.height_m];
  };

  function draw() {
    fit();
    if (!view.dirty) return;
    view.dirty = false;
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    const area = view.info && view.info.area;
    if (!area) {
      ctx.fillStyle = "#9aa3ad";
      ctx.font = `${Math.round(canvas.width / 30)}px system-ui`;
      ctx.fillText("waiting for the CCD's map ...", canvas.width * 0.05, canvas.height * 0.5);
      return;
    }
    if (view.image) {
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(raster, 0, 0, canvas.width, canvas.height);
    }
    const k = canvas.width / area.width_m; // pixels per metre
    const P = view.worldToCanvas;
    drawObstacles(P, k);
    drawSensors(P, k);
    drawPlans(P, k);
    drawRobots(P, k);
  }

  function drawObstacles(P, k) {
    ctx.lineWidth = Math.max(2, k * 0.02);
    for (const o of view.obstacles) {
      const s = o.shape || {};
      ctx.beginPath();
      if (s.type === "rect") {
        const [x0, y0] = P(s.min[0], s.max[1]), [x1, y1] = P(s.max[0], s.min[1]);
        ctx.rect(x0, y0, x1 - x0, y1 - y0);
      } else if (s.type === "circle") {
        const [cx, cy] = P(s.center[0], s.center[1]);
        ctx.arc(cx, cy, s.radius * k, 0, 2 * Math.PI);
      } else if (s.type === "polygon") {
        s.points.forEach(([x, y], i) => { const [px, py] = P(x, y); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
        ctx.closePath();
      } else continue;
      ctx.fillStyle = "rgba(40, 110, 255, 0.35)";
      ctx.fill();
      ctx.strokeStyle = "rgb(60, 140, 255)";
      ctx.stroke();
    }
  }

  function drawSensors(P, k) {
    const r = Math.max(1.5, Math.min(3, k * 0.015));
    ctx.lineWidth = 1;
    ctx.strokeStyle = "rgba(0, 0, 0, 0.8)";
    for (const n of view.sensors) {
      ctx.fillStyle = n.alive ? `hsl(${hue(n.node)}, 85%, 70%)` : "rgb(120, 120, 120)";
      for (let i = 0; i + 1 < n.xy.length; i += 2) {
        const [px, py] = P(n.xy[i], n.xy[i + 1]);
        ctx.fillRect(px - r, py - r, 2 * r, 2 * r);
        ctx.strokeRect(px - r, py - r, 2 * r, 2 * r);
        if (!n.alive) { // a dead node's sensors are crossed out
          ctx.beginPath(); ctx.moveTo(px - r, py - r); ctx.lineTo(px + r, py + r); ctx.stroke();
        }
      }
    }
  }

  function drawPlans(P, k) {
    ctx.lineWidth = Math.max(2, k * 0.025);
    for (const p of view.plans) {
      if (!p.waypoints.length) continue;
      ctx.strokeStyle = `hsla(${robotHue(p.id)}, 95%, 78%, 0.95)`;
      ctx.setLineDash([8, 5]);
      ctx.beginPath();
      p.waypoints.forEach(([x, y], i) => { const [px, py] = P(x, y); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
      ctx.stroke();
      ctx.setLineDash([]);
      const [gx, gy] = P(...p.waypoints[p.waypoints.length - 1]);
      ctx.strokeRect(gx - 6, gy - 6, 12, 12);
    }
  }

  function drawRobots(P, k) {
    const staleAfter = 2000; // ms without a robots document: drawn faded
    const faded = performance.now() - view.robotsAt > staleAfter;
    for (const r of view.robots) {
      const [px, py] = P(r.x, r.y);
      const rad = Math.max(5, r.radius_m * k);
      ctx.globalAlpha = faded || r.age_s > 2 ? 0.4 : 1.0;
      ctx.beginPath();
      ctx.arc(px, py, rad, 0, 2 * Math.PI);
      ctx.fillStyle = `hsl(${robotHue(r.id)}, 95%, 60%)`;
      ctx.fill();
      ctx.lineWidth = 2;
      ctx.strokeStyle = "#fff";
      ctx.stroke();
      ctx.beginPath(); // heading: theta counter-clockwise from +x, canvas y points down
      ctx.moveTo(px, py);
      ctx.lineTo(px + Math.cos(r.theta) * rad * 1.8, py - Math.sin(r.theta) * rad * 1.8);
      ctx.lineWidth = 3;
      ctx.stroke();
      ctx.font = `bold ${Math.max(12, Math.round(rad * 1.1))}px system-ui`;
      ctx.fillStyle = "#fff";
      ctx.fillText(r.id, px + rad + 3, py - rad - 2);
      ctx.globalAlpha = 1.0;
    }
  }

  function frame() { draw(); requestAnimationFrame(frame); }

  // ---- panels -------------------------------------------------------------------------------
  function rows(table, pairs) {
    const body = table.tBodies[0];
    body.replaceChildren();
    for (const [k, v] of pairs) {
      const tr = body.insertRow();
      tr.insertCell().textContent = k;
      tr.insertCell().textContent = v;
    }
  }

  function fillStatus() {
    const s = view.status, c = s.ccd, v = s.viewer;
    const pairs = [];
    if (c) {
      pairs.push(["map version (CCD / viewer)", `${c.map_version} / ${v.map_version ?? "-"}`],
        ["nodes alive", c.nodes_alive], ["sensors alive / known", `${c.sensors_alive} / ${c.sensors_known}`],
        ["readings received", c.readings_received], ["applied", c.readings_applied],
        ["filtered (robot echoes)", c.readings_filtered], ["rejected", c.readings_rejected],
        ["dropped (overload)", c.readings_dropped], ["lost (seq gaps)", c.readings_lost],
        ["uptime", `${c.uptime_s.toFixed(1)} s`], ["status age", `${s.age_s} s`]);
      if (c.tiles && c.tiles.length) pairs.push(["tiles alive", `${c.tiles.filter((t) => t.alive).length} / ${c.tiles.length}`]);
    } else {
      pairs.push(["CCD", "no status yet"], ["viewer map version", v.map_version ?? "-"]);
    }
    pairs.push(["updates applied / missed", `${v.updates_applied} / ${v.updates_missed}`], ["snapshots", v.snapshots]);
    rows($("status"), pairs);
  }

  function fillRobots() {
    const plans = Object.fromEntries(view.plans.map((p) => [p.id, p]));
    rows($("robots"), view.robots.map((r) => {
      const p = plans[r.id];
      const plan = p ? (p.waypoints.length ? `${p.reason}, ${p.waypoints.length} wp` : `no path (${p.detail || "-"})`) : "no plan";
      return [r.id, `(${r.x.toFixed(2)}, ${r.y.toFixed(2)}) m, ${plan}`];
    }));
    const sel = $("robot"), keep = sel.value;
    const ids = view.robots.map((r) => r.id);
    if (ids.join() !== [...sel.options].map((o) => o.value).join()) {
      sel.replaceChildren(...(ids.length ? ids : [""]).map((id) => new Option(id || "(no robot yet)", id)));
      if (ids.includes(keep)) sel.value = keep;
    }
  }

  function say(text, bad) {
    const el = $("message");
    el.textContent = text;
    el.className = bad ? "bad" : "good";
  }

  // ---- operator clicks ----------------------------------------------------------------------
  function eventToWorld(ev) {
    const rect = canvas.getBoundingClientRect();
    const px = (ev.clientX - rect.left) / rect.width * canvas.width;
    const py = (ev.clientY - rect.top) / rect.height * canvas.height;
    return view.canvasToWorld(px, py);
  }

  canvas.addEventListener("mousemove", (ev) => {
    if (!view.info || !view.info.area) return;
    const [x, y] = eventToWorld(ev);
    $("cursor").textContent = `x ${x.toFixed(2)} m, y ${y.toFixed(2)} m`;
  });

  canvas.addEventListener("click", async (ev) => {
    const mode = document.querySelector("input[name=mode]:checked").value;
    if (mode === "watch" || !view.info || !view.info.area) return;
    const [x, y] = eventToWorld(ev);
    let path, body;
    if (mode === "goal") {
      const robot = $("robot").value;
      if (!robot) { say("no robot to send a goal to yet", true); return; }
      path = "api/goal"; body = { robot_id: robot, x, y };
    } else {
      path = "api/obstacle"; body = { x, y, size_m: Number($("box").value) };
    }
    try {
      const resp = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      const doc = await resp.json();
      if (resp.ok) say(doc.summary, false);
      else say(`refused (${resp.status}): ${doc.error}`, true);
    } catch (err) {
      say(`the viewer did not answer: ${err}`, true);
    }
  });

  window.addEventListener("resize", () => { view.dirty = true; });
  connect();
  requestAnimationFrame(frame);
})();
