// rowpilot cab display. Plain JavaScript, no dependencies, no build step.
// The server pushes JSON over /ws: "plan", "track", "history" (once per vehicle
// shown, and on change) and "state" (the newest, at most 10 Hz). Everything is
// drawn on the next animation frame; the page never queues states.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const LED_SIDE = 12;          // LEDs on each side of the centre one
  const LED_STEP_M = 0.02;      // one LED per 2 cm of cross-track error
  const TRACK_STEP_M = 0.5;     // the server's track decimation
  const STEER_SPAN_S = 30;
  const MAX_TRACK = 20000;

  const app = {
    info: null, ws: null, wsOpen: false, retryMs: 500,
    msg: null, state: null, controls: null, server: null,
    vehicle: null,              // the vehicle the server shows this page
    chosen: new URLSearchParams(location.search).get("vehicle"),
    plan: null, track: [], steer: [], steerWhat: "",
    view: { cx: 0, cy: 0, scale: 8, follow: true, fitted: false },
    dirty: false, lastNavStamp: null, pendingLag: [],
  };
  // What the browser test and the lag measurement read.
  const probe = window.rowpilotView = {
    draws: 0, states: 0, segmentsDrawn: 0, trackDrawn: 0, vehicleWorld: null, vehicleScreen: null,
    xteText: "", lag: [], lagParts: [],
  };

  // DOM writes only when something changed: a page redraws 10 times a second.
  function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
  function setClass(el, cls) { if (el.className !== cls) el.className = cls; }
  const shown = {};
  function changed(what, value) {
    const key = JSON.stringify(value);
    if (shown[what] === key) return false;
    shown[what] = key;
    return true;
  }

  function wallNow() { return (performance.timeOrigin + performance.now()) / 1000; }
  function fmt(v, digits, unit) { return v === null || v === undefined ? "–" : v.toFixed(digits) + (unit || ""); }

  // -- lightbar --------------------------------------------------------------------
  const lightbar = $("lightbar");
  const leds = [];
  for (let i = -LED_SIDE; i <= LED_SIDE; i++) {
    const d = document.createElement("div");
    d.className = "led" + (i === 0 ? " center" : "");
    lightbar.appendChild(d);
    leds.push(d);
  }

  function drawLightbar(xte) {
    // xte > 0: the vehicle is left of the line, so the line (and the LEDs) is on the right.
    const n = xte === null ? -1 : Math.min(LED_SIDE, Math.round(Math.abs(xte) / LED_STEP_M));
    const colour = xte === null ? "" : Math.abs(xte) < 0.05 ? "on-g" : Math.abs(xte) < 0.15 ? "on-y" : "on-r";
    leds.forEach((led, idx) => {
      const i = idx - LED_SIDE;
      let cls = "";
      if (n >= 0) {
        if (i === 0) cls = n === 0 ? "on-g" : "";
        else if ((xte > 0 && i > 0 && i <= n) || (xte < 0 && i < 0 && -i <= n)) cls = colour;
      }
      setClass(led, "led" + (i === 0 ? " center" : "") + (cls ? " " + cls : ""));
    });
  }

  // -- the map ---------------------------------------------------------------------
  const map = $("map");
  const mctx = map.getContext("2d");

  const boxes = new Map();
  const observer = new ResizeObserver((entries) => {
    for (const e of entries) boxes.set(e.target, { width: e.contentRect.width, height: e.contentRect.height });
    redraw();
  });
  function resizeCanvas(c) {
    if (!boxes.has(c)) { observer.observe(c); boxes.set(c, c.getBoundingClientRect()); }
    const r = boxes.get(c);
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(r.width * dpr)), h = Math.max(1, Math.round(r.height * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    return { w: r.width, h: r.height, dpr };
  }

  function toScreen(e, n, W, H) {
    const v = app.view;
    return [W / 2 + (e - v.cx) * v.scale, H / 2 - (n - v.cy) * v.scale];
  }

  function fitPlan(W, H) {
    if (!app.plan || !app.plan.segments.length) return;
    let minE = Infinity, maxE = -Infinity, minN = Infinity, maxN = -Infinity;
    for (const s of app.plan.segments) for (const [e, n] of s.points) {
      minE = Math.min(minE, e); maxE = Math.max(maxE, e); minN = Math.min(minN, n); maxN = Math.max(maxN, n);
    }
    const v = app.view;
    const span = Math.max(maxE - minE, maxN - minN, 5);
    v.scale = Math.max(0.5, Math.min(200, 0.8 * Math.min(W, H) / span));
    if (!v.follow) { v.cx = (minE + maxE) / 2; v.cy = (minN + maxN) / 2; }
    v.fitted = true;
  }

  function gridStep(scale) {
    const target = 80 / scale;  // about 80 px between lines
    const steps = [0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000];
    return steps.find((s) => s >= target) || 1000;
  }

  function drawMap() {
    const { w: W, h: H, dpr } = resizeCanvas(map);
    const ctx = mctx;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = "#0e1a12";
    ctx.fillRect(0, 0, W, H);
    const st = app.state, v = app.view;
    if (!v.fitted) fitPlan(W, H);
    const pose = st && st.pose;
    if (v.follow && pose) { v.cx = pose.east_m; v.cy = pose.north_m; }
    // Grid (local metres, north up).
    const step = gridStep(v.scale);
    ctx.strokeStyle = "#1c2b21"; ctx.lineWidth = 1;
    ctx.beginPath();
    const e0 = v.cx - W / 2 / v.scale, e1 = v.cx + W / 2 / v.scale;
    const n0 = v.cy - H / 2 / v.scale, n1 = v.cy + H / 2 / v.scale;
    for (let e = Math.floor(e0 / step) * step; e <= e1; e += step) {
      const [x] = toScreen(e, 0, W, H); ctx.moveTo(x, 0); ctx.lineTo(x, H);
    }
    for (let n = Math.floor(n0 / step) * step; n <= n1; n += step) {
      const [, y] = toScreen(0, n, W, H); ctx.moveTo(0, y); ctx.lineTo(W, y);
    }
    ctx.stroke();
    setText($("scale"), `grid ${step} m · N ↑`);
    // Implement swath along the driven track.
    const outline = st && st.outline;
    const implW = outline ? outline.implement_width_m : 0;
    if (app.track.length > 1 && implW > 0) {
      ctx.strokeStyle = "rgba(46, 204, 113, 0.18)";
      ctx.lineWidth = Math.max(1, implW * v.scale);
      ctx.lineCap = "butt"; ctx.lineJoin = "round";
      polyline(ctx, app.track, W, H);
    }
    // Plan: rows solid, headlands and turns dashed, the current segment highlighted.
    let segs = 0;
    if (app.plan) {
      const current = st && st.nav ? st.nav.segment : -1;
      app.plan.segments.forEach((s, i) => {
        const row = s.kind === "row";
        ctx.setLineDash(row ? [] : [8, 6]);
        ctx.strokeStyle = i === current ? "#3ea6ff" : row ? "#d8dee6" : "#8d98a5";
        ctx.lineWidth = i === current ? 3 : row ? 2 : 1.5;
        polyline(ctx, s.points, W, H);
        segs++;
      });
      ctx.setLineDash([]);
    }
    probe.segmentsDrawn = segs;
    // Driven track.
    if (app.track.length > 1) {
      ctx.strokeStyle = "#2ecc71"; ctx.lineWidth = 2;
      polyline(ctx, app.track, W, H);
    }
    probe.trackDrawn = app.track.length;
    // The vehicle.
    if (pose) {
      drawVehicle(ctx, pose, outline, W, H);
      probe.vehicleWorld = [pose.east_m, pose.north_m];
      probe.vehicleScreen = toScreen(pose.east_m, pose.north_m, W, H);
    }
    setText($("map-note"), app.plan ? `${app.plan.mission_id} · ${app.plan.segments.length} segments`
      : "no plan yet (nav/plan)");
  }

  function polyline(ctx, pts, W, H) {
    if (pts.length < 2) return;
    ctx.beginPath();
    const [x0, y0] = toScreen(pts[0][0], pts[0][1], W, H);
    ctx.moveTo(x0, y0);
    for (let i = 1; i < pts.length; i++) {
      const [x, y] = toScreen(pts[i][0], pts[i][1], W, H);
      ctx.lineTo(x, y);
    }
    ctx.stroke();
  }

  function drawVehicle(ctx, pose, outline, W, H) {
    const h = (pose.heading_deg === null ? 0 : pose.heading_deg) * Math.PI / 180;
    const fwd = [Math.sin(h), Math.cos(h)], left = [-Math.cos(h), Math.sin(h)];
    const o = outline || { length_m: 2, width_m: 1.5, front_m: 1, implement_width_m: 0 };
    const at = (x, y) => toScreen(pose.east_m + x * fwd[0] + y * left[0], pose.north_m + x * fwd[1] + y * left[1], W, H);
    const rear = o.front_m - o.length_m, hw = o.width_m / 2;
    // Implement bar behind the vehicle.
    if (o.implement_width_m > 0) {
      const a = at(rear - 0.3, o.implement_width_m / 2), b = at(rear - 0.3, -o.implement_width_m / 2);
      ctx.strokeStyle = "#ff9f43"; ctx.lineWidth = 4;
      ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
    }
    const corners = [at(o.front_m, hw), at(o.front_m, -hw), at(rear, -hw), at(rear, hw)];
    ctx.fillStyle = app.state && app.state.mode === "auto" ? "rgba(46, 204, 113, 0.85)" : "rgba(241, 196, 15, 0.85)";
    ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath();
    corners.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath(); ctx.fill(); ctx.stroke();
    // Heading arrow (at least 18 px, so it shows when zoomed out).
    const len = Math.max(o.length_m * 0.9, 18 / app.view.scale);
    const tip = at(o.front_m + len, 0), base = at(o.front_m, 0);
    ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(base[0], base[1]); ctx.lineTo(tip[0], tip[1]); ctx.stroke();
    const c = at(0, 0);
    ctx.fillStyle = "#111"; ctx.beginPath(); ctx.arc(c[0], c[1], 3, 0, 2 * Math.PI); ctx.fill();
  }

  // Pan (one pointer), pinch zoom (two), wheel zoom, buttons.
  const pointers = new Map();
  let pinch = null;
  map.addEventListener("pointerdown", (ev) => {
    map.setPointerCapture(ev.pointerId);
    pointers.set(ev.pointerId, [ev.clientX, ev.clientY]);
    if (pointers.size === 2) {
      const [a, b] = [...pointers.values()];
      pinch = { d: Math.hypot(a[0] - b[0], a[1] - b[1]), scale: app.view.scale };
    }
  });
  map.addEventListener("pointermove", (ev) => {
    const prev = pointers.get(ev.pointerId);
    if (!prev) return;
    pointers.set(ev.pointerId, [ev.clientX, ev.clientY]);
    if (pointers.size === 1) {
      const dx = ev.clientX - prev[0], dy = ev.clientY - prev[1];
      if (Math.abs(dx) + Math.abs(dy) > 0) {
        setFollow(false);
        app.view.cx -= dx / app.view.scale; app.view.cy += dy / app.view.scale;
        redraw();
      }
    } else if (pointers.size === 2 && pinch) {
      const [a, b] = [...pointers.values()];
      const d = Math.hypot(a[0] - b[0], a[1] - b[1]);
      app.view.scale = clampScale(pinch.scale * d / Math.max(1, pinch.d));
      redraw();
    }
  });
  const up = (ev) => { pointers.delete(ev.pointerId); if (pointers.size < 2) pinch = null; };
  map.addEventListener("pointerup", up);
  map.addEventListener("pointercancel", up);
  map.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    zoom(ev.deltaY < 0 ? 1.25 : 0.8);
  }, { passive: false });
  function clampScale(s) { return Math.max(0.2, Math.min(400, s)); }
  function zoom(f) { app.view.scale = clampScale(app.view.scale * f); app.view.fitted = true; redraw(); }
  function setFollow(on) { app.view.follow = on; $("follow").classList.toggle("on", on); }
  $("zoom-in").addEventListener("click", () => zoom(1.5));
  $("zoom-out").addEventListener("click", () => zoom(1 / 1.5));
  $("follow").addEventListener("click", () => { setFollow(!app.view.follow); redraw(); });

  // -- steering plot ---------------------------------------------------------------
  const steer = $("steer");
  const sctx = steer.getContext("2d");

  function drawSteer() {
    const { w: W, h: H, dpr } = resizeCanvas(steer);
    const ctx = sctx;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    const s = app.steer;
    const now = app.state ? app.state.t : 0;
    const t0 = now - STEER_SPAN_S;
    let lo = Infinity, hi = -Infinity;
    const unwrap = app.steerWhat === "heading";
    // Tracked: headings unwrapped sample to sample, so a pass through north is no jump.
    const series = [1, 2].map((k) => {
      const out = [];
      let prev = null, offset = 0;
      for (const row of s) {
        let v = row[k];
        if (v === null || row[0] < t0) { prev = null; continue; }
        if (unwrap && prev !== null) {
          let d = v + offset - prev;
          while (d > 180) { offset -= 360; d -= 360; }
          while (d < -180) { offset += 360; d += 360; }
        }
        v += offset;
        prev = v;
        out.push([row[0], v]);
        lo = Math.min(lo, v); hi = Math.max(hi, v);
      }
      return out;
    });
    if (!isFinite(lo)) { lo = -5; hi = 5; }
    if (!unwrap) { const m = Math.max(5, Math.abs(lo), Math.abs(hi)); lo = -m; hi = m; }
    else { const pad = Math.max(2, (hi - lo) * 0.1); lo -= pad; hi += pad; }
    const y = (v) => H - 4 - (v - lo) / (hi - lo) * (H - 8);
    const x = (t) => (t - t0) / STEER_SPAN_S * W;
    ctx.strokeStyle = "#2c333d"; ctx.lineWidth = 1;
    if (!unwrap) { ctx.beginPath(); ctx.moveTo(0, y(0)); ctx.lineTo(W, y(0)); ctx.stroke(); }
    ["#3ea6ff", "#ff9f43"].forEach((colour, k) => {
      const pts = series[k];
      if (pts.length < 2) return;
      ctx.strokeStyle = colour; ctx.lineWidth = 2;
      ctx.beginPath();
      pts.forEach(([t, v], i) => (i ? ctx.lineTo(x(t), y(v)) : ctx.moveTo(x(t), y(v))));
      ctx.stroke();
    });
    ctx.fillStyle = "#8d98a5"; ctx.font = "11px system-ui";
    ctx.fillText(`${hi.toFixed(1)}°`, 4, 12);
    ctx.fillText(`${lo.toFixed(1)}°`, 4, H - 6);
  }

  // -- text ------------------------------------------------------------------------
  function qualityClass(q) { return q === 4 ? "q-good" : q === 5 ? "q-warn" : "q-bad"; }

  function renderText() {
    const st = app.state, ctl = app.controls, srv = app.server;
    // Banner: the link to this server, the router, the vehicle.
    const banner = $("banner");
    let text = "", warn = false;
    if (!app.wsOpen) text = "DISCONNECTED from rowpilot web: reconnecting…";
    else if (srv && !srv.connected) text = `ROUTER NOT CONNECTED: waiting for Zenoh at ${srv.endpoint}`;
    else if (!st) { text = "waiting for a vehicle…"; warn = true; }
    else if (!st.reachable) {
      text = st.silence_s === null ? `UNREACHABLE: ${st.vehicle}: nothing received yet`
        : `UNREACHABLE: ${st.vehicle}: nothing for ${st.silence_s.toFixed(0)} s`;
    }
    banner.hidden = !text;
    setText(banner, text);
    banner.classList.toggle("warn", warn);
    document.body.classList.toggle("stale", !app.wsOpen || !!(st && !st.reachable) || !!(srv && !srv.connected));

    const fleet = (app.msg && app.msg.fleet) || [];
    const picker = $("picker");
    $("picker-wrap").hidden = fleet.length < 2;
    if (fleet.length >= 2) {
      const names = fleet.map((f) => f.vehicle);
      if ([...picker.options].map((o) => o.value).join() !== names.join()) {
        picker.innerHTML = "";
        for (const f of fleet) {
          const o = document.createElement("option");
          o.value = f.vehicle; o.textContent = f.vehicle;
          picker.appendChild(o);
        }
      }
      fleet.forEach((f, i) => {
        picker.options[i].textContent = `${f.vehicle} · ${f.reachable ? (f.mode || "–") : "unreachable"}`
          + (f.alarms ? ` · ${f.alarms} alarm(s)` : "");
      });
      if (st) picker.value = st.vehicle;
    }
    setText($("vehicle-name"), st ? st.vehicle : "–");
    const mode = $("mode");
    setText(mode, st && st.mode ? st.mode.toUpperCase() : "–");
    setClass(mode, "mode " + (st && st.mode ? "mode-" + st.mode : "mode-unknown"));
    setText($("mode-reason"), st && st.mode_reason ? st.mode_reason : "");
    $("mode-reason").title = $("mode-reason").textContent;

    const nav = st && st.nav;
    const xte = nav ? nav.xte_m : null;
    drawLightbar(xte);
    const xteText = xte === null ? "–" : `${xte >= 0 ? "+" : "−"}${Math.abs(xte * 100).toFixed(1)} cm`;
    setText($("xte"), xteText);
    probe.xteText = xteText;
    setClass($("xte"), "xte " + (xte === null ? "" : Math.abs(xte) < 0.05 ? "q-good" : Math.abs(xte) < 0.15 ? "q-warn" : "q-bad"));
    setText($("xte-side"), xte === null ? "cross-track error" :
      Math.abs(xte) < 0.005 ? "on the line" : xte > 0 ? "left of the line · steer right" : "right of the line · steer left");
    setText($("speed"), st && st.speed_mps !== null ? `${(st.speed_mps * 3.6).toFixed(1)} km/h` : "–");
    setText($("where"), nav ? (nav.segment_kind === "row" && nav.row !== null ? `row ${nav.row}` : (nav.segment_kind || "–"))
      + ` · seg ${nav.segment}` + (nav.nudge_m ? ` · shift ${(nav.nudge_m * 100).toFixed(0)} cm` : "") : "–");
    setText($("progress"), nav ? `${(nav.progress * 100).toFixed(1)} %` + (nav.done ? " done" : "") : "–");
    setText($("herr"), nav ? `${nav.heading_error_deg.toFixed(1)}°` : "–");
    setText($("nav-note"), nav && !nav.ready ? `navigator not ready: ${nav.reason}` : "");
    const g = st && st.gnss;
    const gq = $("gnss-q");
    setText(gq, g ? `${g.quality_name} (${g.quality})` : "–");
    setClass(gq, "value " + (g ? qualityClass(g.quality) : ""));
    setText($("gnss-sats"), g ? `${g.sats} · ${g.diff_age_s === null ? "–" : g.diff_age_s.toFixed(1) + " s"}` : "–");

    // Alarms, services and events: rebuilt only when they changed.
    const al = $("alarms");
    const alarms = st ? st.alarms : [];
    if (changed("alarms", alarms)) {
    al.innerHTML = "";
    if (!alarms.length) al.innerHTML = '<li class="none">none</li>';
    for (const a of alarms) {
      const li = document.createElement("li");
      li.className = a.state;
      li.textContent = `${a.state} ${a.code}: ${a.message}`;
      al.appendChild(li);
    }
    }
    const sv = $("services");
    const services = st ? st.services.map((x) => ({ name: x.name, alive: x.alive, status: x.status })) : [];
    if (changed("services", services)) {
    sv.innerHTML = "";
    if (!services.length) sv.innerHTML = '<li class="none">none seen</li>';
    for (const s of services) {
      const li = document.createElement("li");
      li.className = s.alive ? "alive" : "dead";
      li.textContent = `${s.alive ? "✔" : "✘"} ${s.name}` + (s.status && s.status !== "ok" ? ` (${s.status})` : "");
      sv.appendChild(li);
    }
    }
    const ev = $("events");
    const events = (st ? st.events : []).slice(0, 6).map((e) => `${e.source}: ${e.text}`);
    if (changed("events", events)) {
      ev.innerHTML = "";
      for (const text of events) {
        const li = document.createElement("li");
        li.textContent = text;
        ev.appendChild(li);
      }
    }
    // Steering now.
    const sd = st && st.steer;
    setText($("steer-title"), sd && sd.what === "heading" ? "heading: target vs measured (30 s)"
      : "wheel angle: command vs measured (30 s)");
    setText($("steer-now"), sd ? ` now ${fmt(sd.commanded_deg, 1, "°")} / ${fmt(sd.measured_deg, 1, "°")}` : "");

    // Controls.
    if (ctl) {
      for (const [id, key] of [["engage", "engage"], ["disengage", "disengage"], ["ack", "ack"],
        ["nudge-left", "nudge"], ["nudge-right", "nudge"], ["nudge-return", "nudge"]]) {
        const b = $(id), c = ctl[key];
        b.disabled = !c.enabled;
        b.title = c.reason || "";
      }
      setText($("control-reason"), !ctl.engage.enabled && ctl.engage.reason !== "in auto" ? ctl.engage.reason
        : !ctl.disengage.enabled && ctl.disengage.reason !== "in manual" ? ctl.disengage.reason : "");
      if (ctl.last && !app.localReply) showReply(ctl.last);
      const step = `${Math.round(ctl.nudge_step_m * 100)} cm`;
      setText($("nudge-left"), `◀ ${step}`);
      setText($("nudge-right"), `${step} ▶`);
      const ls = $("login-state");
      setText(ls, !ctl.login_configured ? "view only" : ctl.logged_in ? "logged in" : "viewing");
      ls.classList.toggle("in", ctl.logged_in);
      $("login-form").hidden = !ctl.login_configured || ctl.logged_in;
      $("logout").hidden = !ctl.logged_in;
    }
    const pg = app.msg && app.msg.page;
    const lag = probe.lag.length ? median(probe.lag.slice(-50)) : null;
    setText($("footer"), `pages ${srv ? srv.pages : "–"} · received ${probe.states}` +
      (pg ? ` · skipped ${pg.skipped}` : "") + (lag === null ? "" : ` · lag ${(lag * 1000).toFixed(0)} ms`) +
      (st && st.decode_errors ? ` · decode errors ${st.decode_errors}` : ""));
  }

  function median(a) { const s = [...a].sort((x, y) => x - y); return s[Math.floor(s.length / 2)]; }

  function showReply(last) {
    const r = $("reply");
    r.textContent = last.text;
    r.className = "reply " + (last.accepted ? "ok" : "refused");
  }

  // -- the frame -------------------------------------------------------------------
  function redraw() {
    if (app.dirty) return;
    app.dirty = true;
    requestAnimationFrame(frame);
  }

  function frame() {
    app.dirty = false;
    renderText();
    drawMap();
    drawSteer();
    probe.draws++;
    const t = wallNow();
    // Lag: the nav/state's own stamp (its publisher's put) to the end of the frame
    // that drew it; its parts: to the server's push, and to the page's receipt.
    for (const [stamp, pushed, received] of app.pendingLag) {
      probe.lag.push(t - stamp);
      probe.lagParts.push([pushed - stamp, received - pushed, t - received]);
    }
    if (probe.lagParts.length > 5000) probe.lagParts.splice(0, probe.lagParts.length - 5000);
    if (probe.lag.length > 5000) probe.lag.splice(0, probe.lag.length - 5000);
    app.pendingLag = [];
  }
  window.addEventListener("resize", redraw);

  // -- messages --------------------------------------------------------------------
  function onState(msg) {
    app.msg = msg; app.state = msg.state; app.controls = msg.controls; app.server = msg.server;
    probe.states++;
    const st = msg.state;
    if (st && st.vehicle !== app.vehicle) {  // another vehicle: its plan/track/history follow
      app.vehicle = st.vehicle;
    }
    if (st && st.pose) {
      const last = app.track[app.track.length - 1];
      if (!last || Math.hypot(st.pose.east_m - last[0], st.pose.north_m - last[1]) >= TRACK_STEP_M) {
        app.track.push([st.pose.east_m, st.pose.north_m]);
        if (app.track.length > MAX_TRACK) app.track.splice(0, app.track.length - MAX_TRACK);
      }
    }
    if (st && st.steer) {
      if (st.steer.what !== app.steerWhat) { app.steer = []; app.steerWhat = st.steer.what; }
      const last = app.steer[app.steer.length - 1];
      if ((!last || st.t > last[0]) && (st.steer.commanded_deg !== null || st.steer.measured_deg !== null)) {
        app.steer.push([st.t, st.steer.commanded_deg, st.steer.measured_deg]);
        while (app.steer.length && st.t - app.steer[0][0] > STEER_SPAN_S) app.steer.shift();
      }
    }
    if (st && st.nav && st.nav.stamp !== app.lastNavStamp) {
      app.lastNavStamp = st.nav.stamp;
      app.pendingLag.push([st.nav.stamp, msg.server.pushed, wallNow()]);
    }
    redraw();
  }

  function onMessage(ev) {
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    if (msg.type === "state") onState(msg);
    else if (msg.type === "plan") { app.plan = msg.plan; app.view.fitted = false; redraw(); }
    else if (msg.type === "track") { app.track = msg.points; redraw(); }
    else if (msg.type === "history") { app.steer = msg.samples; app.steerWhat = msg.what; redraw(); }
  }

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const q = app.chosen ? `?vehicle=${encodeURIComponent(app.chosen)}` : "";
    const ws = new WebSocket(`${proto}//${location.host}/ws${q}`);
    app.ws = ws;
    ws.onopen = () => { app.wsOpen = true; app.retryMs = 500; redraw(); };
    ws.onmessage = onMessage;
    ws.onclose = () => {
      if (app.ws !== ws) return;
      app.wsOpen = false; redraw();
      setTimeout(connect, app.retryMs);
      app.retryMs = Math.min(5000, app.retryMs * 2);
    };
  }

  function reconnect() {
    const old = app.ws;
    app.ws = null;
    if (old) old.close();
    connect();
  }

  $("picker").addEventListener("change", (ev) => {
    app.chosen = ev.target.value;
    app.plan = null; app.track = []; app.steer = []; app.view.fitted = false;
    if (app.ws && app.wsOpen) app.ws.send(JSON.stringify({ type: "select", vehicle: app.chosen }));
    const url = new URL(location.href); url.searchParams.set("vehicle", app.chosen);
    history.replaceState(null, "", url);
  });

  async function post(path, body) {
    const resp = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body), credentials: "same-origin" });
    let doc = {};
    try { doc = await resp.json(); } catch (e) { /* not JSON */ }
    return { status: resp.status, doc };
  }

  $("login-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const secret = $("secret").value;
    const { status, doc } = await post("/api/login", { secret });
    $("secret").value = "";
    if (status === 200) { setText($("reply"), "logged in"); $("reply").className = "reply ok"; reconnect(); }
    else { $("reply").textContent = `login failed: ${doc.error || status}`; $("reply").className = "reply refused"; }
  });
  $("logout").addEventListener("click", async () => { await post("/api/logout", {}); reconnect(); });

  async function act(action) {
    if (!app.state) return;
    setText($("reply"), `${action}: waiting for the supervisor…`);
    $("reply").className = "reply";
    app.localReply = true;
    const { status, doc } = await post("/api/action", { action, vehicle: app.state.vehicle });
    if (status === 200) showReply(doc);
    else { setText($("reply"), `${action}: ${doc.error || "HTTP " + status}`); $("reply").className = "reply refused"; }
    setTimeout(() => { app.localReply = false; }, 3000);
  }
  $("engage").addEventListener("click", () => act("engage"));
  $("disengage").addEventListener("click", () => act("disengage"));
  $("ack").addEventListener("click", () => act("ack"));
  $("nudge-left").addEventListener("click", () => act("nudge-left"));
  $("nudge-right").addEventListener("click", () => act("nudge-right"));
  $("nudge-return").addEventListener("click", () => act("nudge-return"));

  fetch("/api/info", { credentials: "same-origin" }).then((r) => r.json()).then((info) => {
    app.info = info;
    if (info.view_login && !info.logged_in) {
      $("login-form").hidden = false;
      $("banner").hidden = false;
      setText($("banner"), "log in to view this vehicle");
      $("banner").classList.add("warn");
      $("login-form").addEventListener("submit", () => setTimeout(() => location.reload(), 300));
      return;
    }
    connect();
  }).catch(() => connect());
  redraw();
})();
