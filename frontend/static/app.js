/* liftmon dashboard: plots, local times, uploads, job polling. No third-party code but plotly.js,
   which the service serves from the installed plotly package. */
"use strict";

function pad(n) { return String(n).padStart(2, "0"); }
function localText(d) {
  return d.getFullYear() + "-" + pad(d.getMonth() + 1) + "-" + pad(d.getDate()) + " " +
    pad(d.getHours()) + ":" + pad(d.getMinutes()) + ":" + pad(d.getSeconds());
}
function utcText(d) { return d.toISOString().replace("T", " ").replace(/\.\d+Z$/, "") + " UTC"; }

/* <time datetime="...Z" title="... UTC">: show the viewer's local time, UTC stays on hover */
function localizeTimes(root) {
  root.querySelectorAll("time[datetime]").forEach(function (el) {
    var d = new Date(el.getAttribute("datetime"));
    if (!isNaN(d)) { el.textContent = localText(d); el.title = utcText(d) + " (hover: UTC)"; }
  });
}

/* traces marked meta.utc carry UTC ISO x values: plot them in local time, with UTC in the hover */
function localizeFigure(fig) {
  fig.data.forEach(function (tr) {
    if (!tr.meta || !tr.meta.utc || !tr.x) return;
    var utc = tr.x.map(function (s) { return s ? utcText(new Date(s)) : ""; });
    tr.x = tr.x.map(function (s) { return s ? localText(new Date(s)) : s; });
    if (tr.type === "heatmap") {
      tr.text = (tr.z || []).map(function () { return utc; });
    } else {
      tr.text = utc;
    }
    tr.hovertemplate = (tr.hovertemplate || "%{y}") + "<br>%{x|%Y-%m-%d %H:%M:%S} local<br>%{text}<extra>" +
      (tr.name || "") + "</extra>";
  });
  return fig;
}

function drawPlots() {
  if (!window.Plotly) return;
  document.querySelectorAll("[data-plot]").forEach(function (div) {
    var src = document.getElementById(div.getAttribute("data-plot"));
    if (!src) return;
    var fig = localizeFigure(JSON.parse(src.textContent));
    var svgButton = {
      name: "Download plot as SVG", icon: Plotly.Icons.camera,
      click: function (gd) { Plotly.downloadImage(gd, {format: "svg", filename: div.id}); }
    };
    Plotly.newPlot(div, fig.data, fig.layout, {
      responsive: true, displaylogo: false, modeBarButtonsToAdd: [svgButton],
      toImageButtonOptions: {format: "png", filename: div.id, scale: 2}
    });
  });
}

/* trip page: poll the job until it has finished, then reload to show its results */
function pollJob() {
  var el = document.getElementById("job-status");
  if (!el) return;
  var status = el.getAttribute("data-status");
  if (status !== "queued" && status !== "running") return;
  var shown = document.getElementById("job-progress");
  poll(el.getAttribute("data-status-url"), 1500, function (j) {
    if (shown && j.progress && j.progress.stage) {  /* a long stage: the first trip of a new lift type */
      shown.textContent = j.progress.stage + ": " + j.progress.done + " of " + j.progress.total;
    }
    if (j.status && j.status !== status && j.status !== "running") { window.location.reload(); return true; }
    return false;
  });
}

/* fetch url's JSON every `every` ms and hand it to onJson until that returns true */
function poll(url, every, onJson) {
  var timer = setInterval(function () {
    fetch(url, {credentials: "same-origin", cache: "no-store"}).then(function (r) {
      return r.ok ? r.json() : null;
    }).then(function (j) {
      if (j && onJson(j)) clearInterval(timer);
    }).catch(function () { /* network blip: try again on the next tick */ });
  }, every);
}

/* study page: show the study job's progress until it has finished, then reload for the results */
function pollStudy() {
  var box = document.getElementById("study-job");
  if (!box) return;
  var status = box.getAttribute("data-status");
  if (status !== "queued" && status !== "running") return;
  var url = box.getAttribute("data-status-url");
  var bar = document.getElementById("study-progress");
  var count = document.getElementById("study-count");
  var note = document.getElementById("study-note");
  var badge = document.querySelector("#study-status .badge");
  poll(url, 1000, function (j) {
    if (j.progress) {
      bar.max = Math.max(1, j.progress.total);
      bar.value = j.progress.done;
      count.textContent = j.progress.done + " of " + j.progress.total;
      note.textContent = j.progress.note || "–";
    }
    if (badge && j.status) { badge.textContent = j.status; badge.className = "badge badge-" + j.status; }
    if (j.status === "done" || j.status === "failed") { window.location.reload(); return true; }
    return false;
  });
}

/* alarms: the header checkbox ticks every row */
function selectAll() {
  var all = document.getElementById("select-all");
  if (!all) return;
  all.addEventListener("change", function () {
    document.querySelectorAll("input.pick").forEach(function (c) { c.checked = all.checked; });
  });
}

var CTYPES = {parquet: "application/vnd.apache.parquet", pq: "application/vnd.apache.parquet",
  csv: "text/csv", json: "application/json"};

function el(tag, cls, text) {
  var e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

function uploadOne(file, inst, csrf, list) {
  var li = el("li", "upload-item");
  li.appendChild(el("span", "file-name", file.name));
  var bar = el("progress");
  bar.max = 100; bar.value = 0;
  bar.setAttribute("aria-label", "upload progress of " + file.name);
  li.appendChild(bar);
  var state = el("span", "upload-state", "uploading…");
  li.appendChild(state);
  list.appendChild(li);
  var ext = (file.name.split(".").pop() || "").toLowerCase();
  var xhr = new XMLHttpRequest();
  xhr.open("POST", "/upload/" + encodeURIComponent(inst) + "?filename=" + encodeURIComponent(file.name));
  xhr.setRequestHeader("X-CSRF-Token", csrf);
  xhr.setRequestHeader("Content-Type", CTYPES[ext] || "application/octet-stream");
  xhr.upload.onprogress = function (e) { if (e.lengthComputable) bar.value = 100 * e.loaded / e.total; };
  xhr.onload = function () {
    var body = null;
    try { body = JSON.parse(xhr.responseText); } catch (err) { body = null; }
    if (xhr.status === 202 && body) {
      bar.value = 100;
      li.classList.add("ok");
      state.textContent = body.created ? "accepted, analysing: " : "already stored: ";
      var a = el("a", "trip-link", "trip " + body.trip_uid);
      a.href = body.trip_url;
      state.appendChild(a);
    } else {
      li.classList.add("failed");
      state.textContent = (body && body.detail) ? "rejected (" + xhr.status + ")" :
        "failed: the server answered " + xhr.status;
      var problems = (body && body.problems && body.problems.length) ? body.problems :
        (body && body.detail ? [{channel: null, row: null, message: body.detail}] : []);
      if (problems.length) {
        var ul = el("ul", "problems");
        problems.forEach(function (p) {
          var where = [p.channel ? "channel " + p.channel : null, p.row !== null && p.row !== undefined ? "row " + p.row : null]
            .filter(Boolean).join(", ");
          ul.appendChild(el("li", "problem", (where ? where + ": " : "") + p.message));
        });
        li.appendChild(ul);
      }
    }
  };
  xhr.onerror = function () {
    li.classList.add("failed");
    state.textContent = "failed: the service could not be reached";
  };
  xhr.send(file);
}

function setupUpload() {
  var root = document.getElementById("upload");
  if (!root) return;
  var csrf = root.getAttribute("data-csrf");
  var drop = document.getElementById("drop");
  var input = document.getElementById("files");
  var list = document.getElementById("uploads");
  var inst = document.getElementById("u-inst");
  function send(files) {
    Array.prototype.forEach.call(files, function (f) { uploadOne(f, inst.value, csrf, list); });
  }
  input.addEventListener("change", function () { send(input.files); input.value = ""; });
  drop.addEventListener("keydown", function (e) {
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); input.click(); }
  });
  drop.addEventListener("click", function (e) { if (e.target !== input) input.click(); });
  ["dragenter", "dragover"].forEach(function (t) {
    drop.addEventListener(t, function (e) { e.preventDefault(); drop.classList.add("over"); });
  });
  ["dragleave", "drop"].forEach(function (t) {
    drop.addEventListener(t, function (e) { e.preventDefault(); drop.classList.remove("over"); });
  });
  drop.addEventListener("drop", function (e) { send(e.dataTransfer.files); });
}

document.addEventListener("DOMContentLoaded", function () {
  localizeTimes(document);
  drawPlots();
  pollJob();
  pollStudy();
  selectAll();
  setupUpload();
});
