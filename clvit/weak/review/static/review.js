// clvit review: the expert's page. Plain JavaScript, no build step, nothing loaded from elsewhere.
//
// The server's database is the only truth: every action is one request whose answer is the
// frame as the database now has it, and the grid is refreshed from the server whenever the tab
// comes back into view (another tab or a `clvit weak` command may have changed the project).
"use strict";

(() => {
  const $ = (selector) => document.querySelector(selector);
  const POST_HEADERS = { "Content-Type": "application/json", "X-Clvit-Review": "1" };
  // What the page names and colours comes from the server (clvit/weak/review/app.py, page_config).
  const PAGE = JSON.parse($("#page-config").textContent);
  const FILTERS = PAGE.filters.map((f) => f.name);
  const FILTER = Object.fromEntries(PAGE.filters.map((f) => [f.name, f]));
  const statusText = (status) => (PAGE.statuses[status] || { text: status }).text;
  const LABEL_RGB = PAGE.overlay.label; // the colour the server draws hand labels in
  for (const [status, view] of Object.entries(PAGE.statuses)) {
    document.documentElement.style.setProperty(`--status-${status}`, view.colour);
  }
  const REFRESH_MS = 10000;

  const state = {
    frames: [],        // what the grid shows, in order
    focus: 0,          // index into frames
    order: localStorage.getItem("clvit.order") || "score_desc",
    filter: localStorage.getItem("clvit.filter") || "predicted",
    thumbWidth: 480,
    busy: false,
  };

  // ------------------------------------------------------------------ server
  async function api(method, url, body) {
    const options = { method, cache: "no-store", credentials: "same-origin" };
    if (method !== "GET") {
      options.headers = POST_HEADERS;
      options.body = JSON.stringify(body || {});
    }
    const response = await fetch(url, options);
    let data = null;
    try { data = await response.json(); } catch (_) { /* not JSON */ }
    if (!response.ok) throw new Error((data && data.error) || `${response.status} ${response.statusText}`);
    return data;
  }

  async function fetchFrames() {
    // Every frame, in the chosen order; the filter is applied here so a refresh can update the
    // cards already shown even when they no longer match it (cards do not vanish under you).
    const data = await api("GET", `/api/frames?status=all&order=${encodeURIComponent(state.order)}`);
    showCounts(data.counts);
    return data.frames;
  }

  // ------------------------------------------------------------------ grid
  const grid = $("#grid");

  function matches(frame) { return FILTER[state.filter].statuses.includes(frame.status); }

  async function reload(keepId) {
    const all = await fetchFrames();
    state.frames = all.filter(matches);
    renderGrid();
    const index = keepId == null ? -1 : state.frames.findIndex((f) => f.id === keepId);
    setFocus(index >= 0 ? index : 0, false);
  }

  function refreshQuietly() {
    if (!editor.hidden || state.busy) return;
    enqueue(async () => { // queued behind pending actions, so an older list never overwrites a newer answer
      let all;
      try { all = await fetchFrames(); } catch (_) { return; }
      mergeFrames(all);
    });
  }

  function mergeFrames(all) {
    const shown = new Set(state.frames.map((f) => f.id));
    const focusedId = focusedFrame() ? focusedFrame().id : null;
    const next = all.filter((f) => shown.has(f.id) || matches(f));
    const sameList = next.length === state.frames.length && next.every((f, i) => f.id === state.frames[i].id);
    if (sameList) {
      next.forEach(applyFrame);
      return;
    }
    state.frames = next;
    renderGrid();
    const index = state.frames.findIndex((f) => f.id === focusedId);
    setFocus(index >= 0 ? index : Math.min(state.focus, state.frames.length - 1), false);
  }

  function renderGrid() {
    grid.replaceChildren(...state.frames.map(makeCard));
    const empty = $("#empty");
    empty.hidden = state.frames.length > 0;
    empty.textContent = FILTER[state.filter].empty;
  }

  function overlayUrl(frame) {
    const kind = frame.has_label ? "label" : frame.has_prediction ? "prediction" : null;
    if (!kind) return null;
    return `/frames/${frame.id}/overlay/${kind}.png?w=${state.thumbWidth}&v=${encodeURIComponent(frame.version)}`;
  }

  function makeCard(frame) {
    const card = document.createElement("div");
    card.className = "card";
    card.dataset.id = frame.id;
    card.setAttribute("role", "option");
    card.tabIndex = -1;
    const thumb = document.createElement("div");
    thumb.className = "thumb";
    const image = document.createElement("img");
    image.className = "frame";
    image.loading = "lazy";
    image.alt = frame.name;
    image.src = `/frames/${frame.id}/image?w=${state.thumbWidth}`;
    const overlay = document.createElement("img");
    overlay.className = "overlay";
    overlay.loading = "lazy";
    overlay.alt = "";
    thumb.append(image, overlay);
    const meta = document.createElement("div");
    meta.className = "meta";
    meta.innerHTML = '<span class="name"></span><span class="score"></span><span class="badge"></span>';
    const actions = document.createElement("div");
    actions.className = "card-actions";
    for (const [label, fn] of [["Accept (a)", () => decide("accept")], ["Reject (r)", () => decide("reject")],
                               ["Draw (d)", () => openEditor()]]) {
      const button = document.createElement("button");
      button.type = "button";
      button.textContent = label;
      button.addEventListener("click", (event) => {
        event.stopPropagation();
        button.blur(); // keys go to the grid, not to this button
        setFocus(indexOf(frame.id));
        fn();
      });
      actions.append(button);
    }
    card.append(thumb, meta, actions);
    card.addEventListener("click", () => setFocus(indexOf(frame.id)));
    card.addEventListener("dblclick", () => { setFocus(indexOf(frame.id)); openEditor(); });
    fillCard(card, frame);
    return card;
  }

  function fillCard(card, frame) {
    card.className = `card status-${frame.status}` + (card.classList.contains("focused") ? " focused" : "");
    card.dataset.status = frame.status;
    card.querySelector(".name").textContent = frame.name;
    card.querySelector(".name").title = frame.name;
    card.querySelector(".score").textContent = frame.score == null ? "" : frame.score.toFixed(2);
    card.querySelector(".score").title = "confidence of the prediction";
    const who = frame.decided_by ? ` by ${frame.decided_by}` : "";
    const badge = card.querySelector(".badge");
    badge.textContent = statusText(frame.status);
    badge.title = `${frame.status}${frame.phase != null ? ` (phase ${frame.phase})` : ""}${who}`;
    const overlay = card.querySelector("img.overlay");
    const url = overlayUrl(frame);
    if (url && overlay.getAttribute("src") !== url) overlay.src = url;
    overlay.hidden = !url;
  }

  function indexOf(id) { return state.frames.findIndex((f) => f.id === id); }
  function focusedFrame() { return state.frames[state.focus]; }
  function cardAt(index) { return grid.children[index]; }

  function applyFrame(frame) {
    const index = indexOf(frame.id);
    if (index < 0) return false;
    state.frames[index] = frame;
    fillCard(cardAt(index), frame);
    return true;
  }

  function setFocus(index, scroll = true) {
    if (!state.frames.length) { state.focus = 0; return; }
    index = Math.max(0, Math.min(index, state.frames.length - 1));
    const old = cardAt(state.focus);
    if (old) old.classList.remove("focused");
    state.focus = index;
    const card = cardAt(index);
    card.classList.add("focused");
    card.setAttribute("aria-selected", "true");
    if (scroll) card.scrollIntoView({ block: "nearest", inline: "nearest" });
  }

  function columns() {
    const cards = grid.children;
    if (!cards.length) return 1;
    const top = cards[0].offsetTop;
    let n = 0;
    while (n < cards.length && cards[n].offsetTop === top) n += 1;
    return Math.max(1, n);
  }

  function showCounts(counts) {
    const box = $("#counts");
    box.replaceChildren(...PAGE.counts.map(([key, text]) => {
      const span = document.createElement("span");
      span.className = `c-${key}`;
      span.dataset.count = key;
      span.innerHTML = "<b></b> ";
      span.firstChild.textContent = counts[key];
      span.append(text);
      return span;
    }));
  }

  // ------------------------------------------------------------------ actions
  // Actions run one after another in the order the keys were pressed (a fast expert may press
  // a, a, r before the first answer is back); the frame an action is for is fixed at the key press.
  let queue = Promise.resolve();
  function enqueue(fn) {
    queue = queue.then(async () => {
      state.busy = true;
      try { await fn(); } catch (error) { toast(error.message, true); } finally { state.busy = false; }
    });
    return queue;
  }

  function decide(action) {
    const frame = focusedFrame();
    if (!frame) return queue;
    if (!frame.has_prediction) { toast(`${frame.name} has no prediction yet`, true); return queue; }
    setFocus(state.focus + 1);
    return enqueue(async () => {
      const data = await api("POST", `/api/frames/${frame.id}/decision`, { action });
      applyFrame(data.frame);
      showCounts(data.counts);
      toast(`${action === "accept" ? "Accepted" : "Rejected"} ${frame.name} · u to undo`);
    });
  }

  function undo() {
    return enqueue(async () => {
      const data = await api("POST", "/api/undo", { frame_id: null });
      showCounts(data.counts);
      if (!data.frame) { toast("Nothing to undo"); return; }
      if (!applyFrame(data.frame)) await reload(data.frame.id); // not shown here: fetch the list again
      const index = indexOf(data.frame.id);
      if (index >= 0) setFocus(index);
      toast(`Undone: ${data.frame.name} is ${statusText(data.frame.status)} again`);
    });
  }

  function setOrder(order) {
    state.order = order;
    localStorage.setItem("clvit.order", order);
    $("#order").textContent = order === "score_asc" ? "Least confident first" : "Most confident first";
  }

  function setFilter(filter) {
    state.filter = filter;
    localStorage.setItem("clvit.filter", filter);
    $("#filter").value = filter;
  }

  let toastTimer = null;
  function toast(text, isError = false) {
    const box = $("#toast");
    box.textContent = text;
    box.classList.toggle("error", isError);
    box.hidden = false;
    clearTimeout(toastTimer);
    toastTimer = setTimeout(() => { box.hidden = true; }, isError ? 5000 : 2200);
  }

  // ------------------------------------------------------------------ editor
  const editor = $("#editor");
  const canvas = $("#canvas");
  const context = canvas.getContext("2d");
  const layer = document.createElement("canvas"); // the label being drawn, composed over the frame
  const layerContext = layer.getContext("2d");
  const ed = { frame: null, image: null, bases: {}, shapes: [], line: [], stroke: null, cursor: null, tool: "polyline" };

  function loadImage(url) {
    return new Promise((resolve, reject) => {
      const image = new Image();
      image.onload = () => resolve(image);
      image.onerror = () => reject(new Error(`cannot load ${url}`));
      image.src = url;
    });
  }

  async function openEditor() {
    const frame = focusedFrame();
    if (!frame || !editor.hidden) return;
    try {
      const v = encodeURIComponent(frame.version);
      const [image, prediction, label] = await Promise.all([
        loadImage(`/frames/${frame.id}/image`),
        frame.has_prediction ? loadImage(`/frames/${frame.id}/overlay/prediction.png?v=${v}`) : null,
        frame.has_label ? loadImage(`/frames/${frame.id}/overlay/label.png?v=${v}`) : null,
      ]);
      Object.assign(ed, { frame, image, bases: { prediction, label }, shapes: [], line: [], stroke: null, cursor: null });
    } catch (error) { toast(error.message, true); return; }
    canvas.width = layer.width = ed.image.naturalWidth;
    canvas.height = layer.height = ed.image.naturalHeight;
    const base = $("#base");
    base.querySelector('[value="prediction"]').disabled = !ed.bases.prediction;
    base.querySelector('[value="label"]').disabled = !ed.bases.label;
    // A rejected prediction is wrong: start from nothing. A prediction still to review is
    // usually nearly right: start from it and fix it with brush and eraser.
    base.value = ed.bases.label ? "label" : (ed.bases.prediction && frame.status !== "rejected" ? "prediction" : "empty");
    setTool(base.value === "empty" ? "polyline" : "brush");
    $("#editor-title").textContent = `${frame.name} · ${statusText(frame.status)}`;
    editor.hidden = false;
    fitCanvas();
    draw();
  }

  function closeEditor() {
    editor.hidden = true;
    ed.frame = null;
  }

  function fitCanvas() {
    const stage = $("#stage");
    const room = { w: stage.clientWidth - 24, h: stage.clientHeight - 24 };
    const scale = Math.min(room.w / canvas.width, room.h / canvas.height, 6);
    canvas.style.width = `${Math.floor(canvas.width * scale)}px`;
    canvas.style.height = `${Math.floor(canvas.height * scale)}px`;
  }

  function setTool(tool) {
    ed.tool = tool;
    for (const button of document.querySelectorAll("[data-tool]")) {
      button.classList.toggle("active", button.dataset.tool === tool);
      button.setAttribute("aria-checked", String(button.dataset.tool === tool));
    }
    $("#editor-hint").textContent = {
      polyline: "Polyline: click along the caveline to add points, Enter (or double-click) to finish the line, " +
                "Backspace removes the last point. Draw several lines if it branches; s saves.",
      brush: "Brush: drag to paint caveline pixels. s saves.",
      eraser: "Eraser: drag to remove pixels (also from the prediction you started from). s saves.",
    }[tool];
    draw();
  }

  function lineWidth() { return Number($("#width").value); }

  function setWidth(px) {
    const input = $("#width");
    input.value = String(Math.max(Number(input.min), Math.min(Number(input.max), px)));
    $("#width-value").textContent = `${input.value} px`;
    draw();
  }

  function imagePoint(event) {
    const rect = canvas.getBoundingClientRect();
    const x = ((event.clientX - rect.left) * canvas.width) / rect.width;
    const y = ((event.clientY - rect.top) * canvas.height) / rect.height;
    return [Math.round(x * 100) / 100, Math.round(y * 100) / 100];
  }

  function drawShape(ctx, shape) {
    ctx.save();
    ctx.globalCompositeOperation = shape.erase ? "destination-out" : "source-over";
    ctx.strokeStyle = ctx.fillStyle = LABEL_RGB;
    ctx.lineWidth = shape.width_px;
    ctx.lineCap = ctx.lineJoin = "round";
    const points = shape.points;
    if (points.length === 1) {
      ctx.beginPath();
      ctx.arc(points[0][0], points[0][1], shape.width_px / 2, 0, 2 * Math.PI);
      ctx.fill();
    } else {
      ctx.beginPath();
      ctx.moveTo(points[0][0], points[0][1]);
      for (const [x, y] of points.slice(1)) ctx.lineTo(x, y);
      ctx.stroke();
    }
    ctx.restore();
  }

  function pendingShapes() {
    const out = [...ed.shapes];
    if (ed.stroke) out.push(ed.stroke);
    if (ed.line.length) out.push({ type: "polyline", points: ed.line, width_px: lineWidth(), erase: false });
    return out;
  }

  let drawQueued = false;
  function draw() {
    if (drawQueued || editor.hidden || !ed.image) return;
    drawQueued = true;
    requestAnimationFrame(() => {
      drawQueued = false;
      if (!ed.image) return;
      context.clearRect(0, 0, canvas.width, canvas.height);
      context.drawImage(ed.image, 0, 0);
      layerContext.clearRect(0, 0, layer.width, layer.height);
      const base = ed.bases[$("#base").value];
      if (base) layerContext.drawImage(base, 0, 0);
      for (const shape of pendingShapes()) drawShape(layerContext, shape);
      context.globalAlpha = 0.8;
      context.drawImage(layer, 0, 0);
      context.globalAlpha = 1;
      const scale = canvas.width / canvas.getBoundingClientRect().width || 1; // image px per screen px
      if (ed.line.length) { // the line in progress: its points, and a rubber band to the pointer
        context.save();
        context.fillStyle = "white";
        context.strokeStyle = "rgba(0, 0, 0, .8)";
        context.lineWidth = scale;
        for (const [x, y] of ed.line) {
          context.beginPath();
          context.arc(x, y, 3.5 * scale, 0, 2 * Math.PI);
          context.fill();
          context.stroke();
        }
        if (ed.cursor && ed.tool === "polyline") {
          const [lx, ly] = ed.line[ed.line.length - 1];
          context.setLineDash([6 * scale, 4 * scale]);
          context.strokeStyle = "white";
          context.beginPath();
          context.moveTo(lx, ly);
          context.lineTo(ed.cursor[0], ed.cursor[1]);
          context.stroke();
        }
        context.restore();
      }
      if (ed.cursor && ed.tool !== "polyline") { // the brush's footprint
        context.save();
        context.strokeStyle = ed.tool === "eraser" ? "#ff5c5c" : "white";
        context.lineWidth = scale;
        context.beginPath();
        context.arc(ed.cursor[0], ed.cursor[1], lineWidth() / 2, 0, 2 * Math.PI);
        context.stroke();
        context.restore();
      }
    });
  }

  function finishLine() {
    if (ed.line.length) {
      ed.shapes.push({ type: "polyline", points: ed.line, width_px: lineWidth(), erase: false });
      ed.line = [];
      draw();
    }
  }

  function undoStroke() {
    if (ed.line.length) ed.line.pop();
    else ed.shapes.pop();
    draw();
  }

  async function saveLabel() {
    finishLine();
    const frame = ed.frame;
    const body = { shapes: ed.shapes, base: $("#base").value };
    await enqueue(async () => {
      const data = await api("POST", `/api/frames/${frame.id}/label`, body);
      closeEditor();
      applyFrame(data.frame);
      showCounts(data.counts);
      toast(`Saved the hand label of ${frame.name} (${data.pixels} caveline pixels) · u to undo`);
    });
  }

  canvas.addEventListener("pointerdown", (event) => {
    if (event.button !== 0) return;
    const point = imagePoint(event);
    if (ed.tool === "polyline") {
      const last = ed.line[ed.line.length - 1];
      if (!last || Math.hypot(point[0] - last[0], point[1] - last[1]) >= 1) ed.line.push(point);
    } else {
      ed.stroke = { type: "polyline", points: [point], width_px: lineWidth(), erase: ed.tool === "eraser" };
      canvas.setPointerCapture(event.pointerId);
    }
    draw();
  });
  canvas.addEventListener("pointermove", (event) => {
    ed.cursor = imagePoint(event);
    if (ed.stroke) {
      const last = ed.stroke.points[ed.stroke.points.length - 1];
      if (Math.hypot(ed.cursor[0] - last[0], ed.cursor[1] - last[1]) >= 1) ed.stroke.points.push(ed.cursor);
    }
    draw();
  });
  const endStroke = () => {
    if (ed.stroke) { ed.shapes.push(ed.stroke); ed.stroke = null; draw(); }
  };
  canvas.addEventListener("pointerup", endStroke);
  canvas.addEventListener("pointercancel", endStroke);
  canvas.addEventListener("pointerleave", () => { ed.cursor = null; draw(); });
  canvas.addEventListener("dblclick", () => { if (ed.tool === "polyline") finishLine(); });

  for (const button of document.querySelectorAll("[data-tool]")) {
    button.addEventListener("click", () => setTool(button.dataset.tool));
  }
  $("#width").addEventListener("input", () => setWidth(lineWidth()));
  $("#base").addEventListener("change", draw);
  $("#undo-shape").addEventListener("click", undoStroke);
  $("#clear").addEventListener("click", () => { ed.shapes = []; ed.line = []; draw(); });
  $("#cancel").addEventListener("click", closeEditor);
  $("#save").addEventListener("click", saveLabel);
  window.addEventListener("resize", () => { if (!editor.hidden) { fitCanvas(); draw(); } });

  // ------------------------------------------------------------------ keyboard
  function onEditorKey(event) {
    const key = event.key;
    if ((event.ctrlKey || event.metaKey) && key.toLowerCase() === "z") { undoStroke(); return true; }
    if (event.ctrlKey || event.metaKey || event.altKey) return false;
    if (key === "Enter") finishLine();
    else if (key === "Backspace") { ed.line.pop(); draw(); }
    else if (key === "Escape") { if (ed.line.length) { ed.line = []; draw(); } else closeEditor(); }
    else if (key === "p") setTool("polyline");
    else if (key === "b") setTool("brush");
    else if (key === "e") setTool("eraser");
    else if (key === "[") setWidth(lineWidth() - 1);
    else if (key === "]") setWidth(lineWidth() + 1);
    else if (key === "s") saveLabel();
    else return false;
    return true;
  }

  function onGridKey(event) {
    const key = event.key;
    if ((event.ctrlKey || event.metaKey) && key.toLowerCase() === "z") { undo(); return true; }
    if (event.ctrlKey || event.metaKey || event.altKey) return false;
    if (key === "a") decide("accept");
    else if (key === "r") decide("reject");
    else if (key === "u") undo();
    else if (key === "j" || key === "ArrowRight") setFocus(state.focus + 1);
    else if (key === "k" || key === "ArrowLeft") setFocus(state.focus - 1);
    else if (key === "ArrowDown") setFocus(state.focus + columns());
    else if (key === "ArrowUp") setFocus(state.focus - columns());
    else if (key === "Home") setFocus(0);
    else if (key === "End") setFocus(state.frames.length - 1);
    else if (key === "d" || key === "Enter") openEditor();
    else if (key === "o") { setOrder(state.order === "score_desc" ? "score_asc" : "score_desc"); reload(); }
    else if (key === "f") { setFilter(FILTERS[(FILTERS.indexOf(state.filter) + 1) % FILTERS.length]); reload(); }
    else if (key === "h") toggleOverlay();
    else if (key === "?") $("#help").hidden = false;
    else return false;
    return true;
  }

  document.addEventListener("keydown", (event) => {
    const target = event.target;
    if (target instanceof HTMLSelectElement || (target instanceof HTMLInputElement && target.type !== "range")) return;
    if (!$("#help").hidden) {
      if (event.key === "Escape" || event.key === "?") $("#help").hidden = true;
      event.preventDefault();
      return;
    }
    const handled = editor.hidden ? onGridKey(event) : onEditorKey(event);
    if (handled) event.preventDefault();
  });

  function toggleOverlay() {
    const hidden = document.body.classList.toggle("no-overlay");
    $("#toggle-overlay").textContent = hidden ? "Show overlay" : "Hide overlay";
  }

  // ------------------------------------------------------------------ start
  $("#filter").addEventListener("change", (event) => { setFilter(event.target.value); event.target.blur(); reload(); });
  $("#order").addEventListener("click", () => { setOrder(state.order === "score_desc" ? "score_asc" : "score_desc"); reload(); });
  $("#toggle-overlay").addEventListener("click", toggleOverlay);
  $("#help-button").addEventListener("click", () => { $("#help").hidden = false; });
  $("#help-close").addEventListener("click", () => { $("#help").hidden = true; });
  window.addEventListener("focus", refreshQuietly);
  document.addEventListener("visibilitychange", () => { if (!document.hidden) refreshQuietly(); });
  setInterval(() => { if (!document.hidden) refreshQuietly(); }, REFRESH_MS);

  async function start() {
    if (!FILTERS.includes(state.filter)) state.filter = "predicted";
    if (!["score_desc", "score_asc"].includes(state.order)) state.order = "score_desc";
    setOrder(state.order);
    setFilter(state.filter);
    setWidth(lineWidth());
    try {
      const summary = await api("GET", "/api/summary");
      if (summary.width && summary.height) {
        document.documentElement.style.setProperty("--aspect", `${summary.width} / ${summary.height}`);
        state.thumbWidth = Math.min(summary.width, 480);
      }
      $("#phase").textContent = summary.phase ? `phase ${summary.phase}` : "";
      await reload();
      document.body.dataset.ready = "1"; // for the browser tests
    } catch (error) {
      toast(error.message, true);
    }
  }
  start();
})();
