// The page to try bi3d-serve. It calls the same API a client would (POST /depth, GET /v1/model) and
// nothing else; user content is only ever shown as images or set as text, never parsed as HTML.
'use strict';

(() => {
  const $ = (id) => document.getElementById(id);

  const state = {
    model: null,       // GET /v1/model
    left: null,        // Blob of the left view
    right: null,
    pairName: '',      // shown in the history and download names
    seq: 0,            // number of the latest request the page sent
    controller: null,  // aborts the request in flight when a newer one starts
    timer: 0,          // debounce of slider moves
    resultUrl: null,   // object URL of the picture shown
    viewUrls: [],
  };

  // Button labels of the answer formats; which formats a mode has, their file extension and whether
  // they need a calibration come from GET /v1/model (`formats`), the colours from its `color_ramp`.
  const LABELS = {
    binary: { png: 'mask PNG', confidence: 'confidence PNG', color: 'overlay PNG', npy: 'P(closer) NPY',
      ply: 'closer points PLY' },
    quantized: { png: 'levels PNG', npy: 'disparity NPY' },
    uncertainty: 'σ NPY (px)', uncertainty16: 'σ PNG (px·256)', uncertainty_m: 'σ NPY (m)',
    selective: { png: 'KITTI disparity PNG', labels: 'labels PNG' },
    full: { png: 'KITTI disparity PNG' },
    any: { color: 'colour PNG', npy: 'disparity NPY', json: 'JSON', pfm: 'disparity PFM',
      depth: 'depth NPY (m)', depth16: 'depth PNG (mm)', ply: 'point cloud PLY' },
  };
  const label = (m, f) => (LABELS[m] && LABELS[m][f]) || LABELS.any[f] || LABELS[f] || f;
  const formatsOf = (m) => (state.model && state.model.formats && state.model.formats[m]) || [];
  const RAMP = () => ((state.model && state.model.color_ramp) || []).map((s) => [s.at, s.rgb]);
  function ramp(t) {
    const stops = RAMP();
    if (stops.length < 2) return [128, 128, 128];
    t = Number.isFinite(t) ? Math.min(1, Math.max(0, t)) : 0;
    let i = stops.findIndex(([x]) => x >= t);
    if (i < 0) i = stops.length - 1;
    i = Math.max(i, 1);
    const [x0, c0] = stops[i - 1];
    const [x1, c1] = stops[i];
    const f = (t - x0) / (x1 - x0);
    return c0.map((c, k) => Math.round(c + f * (c1[k] - c)));
  }
  const rgb = (c) => `rgb(${c[0]}, ${c[1]}, ${c[2]})`;

  // ---------------------------------------------------------------- small helpers

  function el(tag, props = {}, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(props)) {
      if (k === 'class') e.className = v;
      else if (k === 'text') e.textContent = v;
      else e.setAttribute(k, v);
    }
    e.append(...children);
    return e;
  }

  const mode = () => document.querySelector('input[name=mode]:checked').value;

  /// Focal length and baseline when both are given and positive, else null.
  function calibration() {
    const f = parseFloat($('focal').value);
    const b = parseFloat($('baseline').value);
    return f > 0 && b > 0 && Number.isFinite(f) && Number.isFinite(b) ? { f, b } : null;
  }

  const metres = (d, cal) => (cal && d > 0 ? cal.f * cal.b / d : null);
  function fmtM(z) {
    if (z === null || !Number.isFinite(z)) return '∞';
    return z >= 100 ? `${z.toFixed(0)} m` : z >= 10 ? `${z.toFixed(1)} m` : `${z.toFixed(2)} m`;
  }
  function pxAndM(d, cal) {
    const z = metres(d, cal);
    return z === null ? `${d} px` : `${d} px (${fmtM(z)})`;
  }

  function showError(message) {
    const box = $('error');
    box.textContent = message;
    box.hidden = false;
  }
  function clearError() {
    $('error').hidden = true;
    $('error').textContent = '';
  }
  const setStatus = (text) => { $('status').textContent = text; };

  /// The message of an API error answer ({"error": {"code", "message"}}), made readable.
  async function errorText(r) {
    let code = '';
    let message = '';
    try {
      const j = await r.json();
      code = j.error.code;
      message = j.error.message;
    } catch (_) {
      message = r.statusText || 'no explanation in the answer';
    }
    if (r.status === 429) {
      const after = r.headers.get('retry-after');
      return `The server is busy (${code}): ${message}${after ? ` Retry in ${after} s.` : ''}`;
    }
    if (r.status === 413) return `Too large (${code}): ${message}`;
    if (r.status === 503) return `The server is not ready (${code}): ${message}`;
    return `The server refused the request (${r.status} ${code}): ${message}`;
  }

  async function getJson(url) {
    const r = await fetch(url);
    if (!r.ok) throw new Error(await errorText(r));
    return r.json();
  }

  // ---------------------------------------------------------------- the model and its planes

  function head(m) {
    return m === 'selective' || m === 'full' ? (state.model.continuous || state.model.binary) : state.model.binary;
  }

  /// The fence slider: planes in px (the model's plane step up to its range), or, with a
  /// calibration, distances in metres on a logarithmic scale between the nearest and the farthest
  /// plane.
  const FENCE_STEPS = 200;
  function fencePlanes() {
    const h = state.model.binary;
    const step = h.plane_step_px;
    const top = Math.floor((h.max_disparity_px - 1) / step) * step;
    return { step, lo: step, hi: Math.max(step, top) };
  }
  function fenceDepthRange(cal) {
    const p = fencePlanes();
    return { near: cal.f * cal.b / p.hi, far: cal.f * cal.b / p.lo };
  }
  function fenceDepthAt(pos, cal) {
    const r = fenceDepthRange(cal);
    return r.near * Math.pow(r.far / r.near, pos / FENCE_STEPS);
  }
  function configureFence(keepDisparity) {
    const s = $('fence');
    const cal = calibration();
    const p = fencePlanes();
    const d = keepDisparity ?? (s.dataset.unit === 'm'
      ? metres(fenceDepthAt(+s.value, state.lastCal), state.lastCal)
      : +s.value);
    if (cal) {
      s.min = 0; s.max = FENCE_STEPS; s.step = 1;
      const r = fenceDepthRange(cal);
      const z = Math.min(r.far, Math.max(r.near, cal.f * cal.b / (d || p.lo)));
      s.value = Math.round(FENCE_STEPS * Math.log(z / r.near) / Math.log(r.far / r.near));
      s.dataset.unit = 'm';
    } else {
      s.min = p.lo; s.max = p.hi; s.step = p.step;
      s.value = Math.min(p.hi, Math.max(p.lo, Math.round((d || p.lo) / p.step) * p.step));
      s.dataset.unit = 'px';
    }
    state.lastCal = cal;
    showFence();
  }
  function showFence() {
    const s = $('fence');
    const cal = calibration();
    $('fence-value').textContent = s.dataset.unit === 'm' && cal
      ? `${fmtM(fenceDepthAt(+s.value, cal))} (≈ ${(cal.f * cal.b / fenceDepthAt(+s.value, cal)).toFixed(1)} px)`
      : `${s.value} px${cal ? ` (${fmtM(metres(+s.value, cal))})` : ''}`;
  }

  function configureRange() {
    const h = head('selective');
    const step = h.plane_step_px;
    const hi = Math.floor(h.max_disparity_px / step) * step;
    for (const id of ['sel-min', 'sel-max']) {
      const s = $(id);
      s.min = 0; s.max = hi; s.step = step;
    }
    $('sel-min').value = 2 * step;
    $('sel-max').value = Math.round(hi / 4 / step) * step;
    showRange();
  }
  function showRange(moved) {
    const a = $('sel-min');
    const b = $('sel-max');
    const step = +a.step || 1;
    if (+a.value > +b.value - step) {
      if (moved === b) a.value = Math.max(+a.min, +b.value - step);
      else b.value = Math.min(+b.max, +a.value + step);
      if (+a.value > +b.value - step) a.value = +b.value - step;
    }
    const cal = calibration();
    $('sel-value').textContent = `${pxAndM(+a.value, cal)} to ${pxAndM(+b.value, cal)}`;
  }
  function configureLevels() {
    const h = state.model.binary;
    const step = h.plane_step_px;
    const top = $('levels-top');
    top.min = 2 * step;
    top.max = Math.floor(h.max_disparity_px / step) * step;
    top.step = step;
    top.value = top.max;
    $('levels').max = String(Math.min(h.max_levels || 16, 64));
    showLevels();
  }
  function showLevels() {
    $('levels-value').textContent = `${$('levels').value} levels (${$('levels').value - 1} planes)`;
    const top = $('levels-top');
    const whole = +top.value >= +top.max;
    $('levels-top-value').textContent = `${pxAndM(+top.value, calibration())}${whole ? ' (the whole range)' : ''}`;
  }
  /// Quantized planes spread over (0, top) when top is below the model's range: N levels are the
  /// N - 1 planes top·k/N, snapped to the plane step (duplicates dropped); null for the whole range
  /// (the API's own levels=N).
  function levelPlanes() {
    const top = $('levels-top');
    if (+top.value >= +top.max) return null;
    const n = +$('levels').value;
    const step = +top.step;
    const planes = [];
    for (let k = 1; k < n; k += 1) {
      const d = Math.max(step, Math.round((+top.value * k) / n / step) * step);
      if (!planes.includes(d)) planes.push(d);
    }
    return planes;
  }

  /// The σ bound of the slider in px, or null at its right end (no bound).
  function sigmaBound() {
    const s = $('max-sigma');
    return +s.value >= +s.max ? null : +s.value;
  }
  function showSigmaBound() {
    const b = sigmaBound();
    $('max-sigma-value').textContent = b === null ? 'off (every pixel)' : `${b.toFixed(1)} px`;
  }
  /// What the picture shows: the depth, or each pixel's σ (px, or metres with a calibration).
  function view() {
    const v = $('view').value;
    return mode() === 'binary' || (v === 'uncertainty_m' && !calibration()) ? 'depth' : v;
  }

  function showControls() {
    const m = mode();
    for (const name of ['binary', 'quantized', 'selective', 'full']) $(`controls-${name}`).hidden = name !== m;
    $('controls-cdf').hidden = m === 'binary';
    $('controls-uncertainty').hidden = m === 'binary';
    $('view').querySelector('option[value=uncertainty_m]').disabled = !calibration();
    // the model's rule for small pairs (binary and quantized), and the factors it accepts
    const rule = state.model && state.model.binary && state.model.binary.upscale;
    $('controls-upscale').hidden = !rule || !(m === 'binary' || m === 'quantized');
    for (const o of $('upscale').options) {
      const f = Number(o.value);
      o.disabled = Number.isFinite(f) && f > 1 && (!rule || f > rule.max_factor);
    }
  }

  // ---------------------------------------------------------------- the request

  /// The query of the current controls, answering in `format`.
  function query(format) {
    const m = mode();
    const p = new URLSearchParams({ mode: m });
    const cal = calibration();
    if (m === 'binary') {
      const s = $('fence');
      if (s.dataset.unit === 'm' && cal) p.set('depth_m', fenceDepthAt(+s.value, cal).toPrecision(6));
      else p.set('disparity', s.value);
    } else if (m === 'quantized') {
      const planes = levelPlanes();
      if (planes) p.set('planes', planes.join(','));
      else p.set('levels', $('levels').value);
    } else if (m === 'selective') {
      p.set('min', $('sel-min').value);
      p.set('max', $('sel-max').value);
    }
    if (m !== 'binary' && $('cdf').value !== 'monotone') p.set('cdf', $('cdf').value);
    if ((m === 'binary' || m === 'quantized') && !$('controls-upscale').hidden && $('upscale').value !== '1') {
      p.set('upscale', $('upscale').value);
    }
    if (cal) {
      p.set('focal_px', String(cal.f));
      p.set('baseline_m', String(cal.b));
    }
    const bound = sigmaBound();
    if (m !== 'binary' && bound !== null) p.set('max_uncertainty_px', String(bound));
    // an empty or unreadable budget is none; the server checks the range and says why
    const budget = $('budget').value.trim();
    if (budget !== '') p.set('budget_ms', budget);
    p.set('format', format);
    return p;
  }

  function form() {
    const f = new FormData();
    f.append('left', state.left, 'left.png');
    f.append('right', state.right, 'right.png');
    return f;
  }

  function schedule(delay = 150) {
    clearTimeout(state.timer);
    state.timer = setTimeout(run, delay);
  }

  /// Sends the current query, aborting the one in flight; only the newest answer is shown.
  async function run() {
    clearTimeout(state.timer);
    if (!state.model || !state.left || !state.right) return;
    const limit = state.model.limits && state.model.limits.max_body_bytes;
    const size = state.left.size + state.right.size;
    if (limit && size > limit) {
      // the server would refuse it (413 body_too_large) after the whole upload: say so at once
      showError(`The pair is ${(size / 1048576).toFixed(1)} MB, over the server's upload limit of ${(limit / 1048576).toFixed(0)} MB (--max-body-bytes): send smaller images.`);
      setStatus('not sent');
      return;
    }
    if (state.controller) state.controller.abort();
    const controller = new AbortController();
    state.controller = controller;
    const seq = ++state.seq;
    const shows = view();
    const q = query(shows === 'depth' ? 'color' : shows);
    const t0 = performance.now();
    $('result').classList.add('stale');
    setStatus(`request #${seq}: ${q.get('mode')}…`);
    let r;
    try {
      r = await fetch(`/depth?${q}`, { method: 'POST', body: form(), signal: controller.signal });
    } catch (e) {
      if (e.name === 'AbortError') return;
      if (seq === state.seq) {
        showError(`The server could not be reached: ${e.message}`);
        setStatus(`request #${seq} failed`);
      }
      return;
    }
    if (!r.ok) {
      const text = await errorText(r);
      if (seq !== state.seq) return;
      showError(text);
      setStatus(`request #${seq} failed`);
      history(seq, q, `${r.status}: ${text}`, true);
      $('result').dataset.error = String(seq);
      return;
    }
    let blob;
    let sigmaRange = null;
    try {
      blob = await r.blob();
      if (shows !== 'depth') [blob, sigmaRange] = await sigmaPicture(blob);
    } catch (e) {
      if (e.name === 'AbortError') return;
      if (seq === state.seq) showError(`The uncertainty could not be shown: ${e.message}`);
      return;
    }
    if (seq !== state.seq) return;
    const roundTrip = performance.now() - t0;
    clearError();
    const img = $('result');
    if (state.resultUrl) URL.revokeObjectURL(state.resultUrl);
    state.resultUrl = URL.createObjectURL(blob);
    img.src = state.resultUrl;
    img.classList.remove('stale');
    const h = (name) => r.headers.get(`x-bi3d-${name}`);
    const planes = (h('planes') || '').split(',').filter((x) => x !== '').map(Number);
    img.dataset.seq = String(seq);
    img.dataset.mode = h('mode') || '';
    img.dataset.planes = h('planes') || '';
    img.dataset.view = shows;
    delete img.dataset.error;
    showCost(h, planes, roundTrip);
    showCaption(h, planes);
    if (sigmaRange) showSigmaLegend(shows, sigmaRange);
    else showLegend(h, planes);
    showDownloads();
    setStatus(`answered request #${seq}`);
    history(seq, q, `${planes.length} plane${planes.length === 1 ? '' : 's'}, server ${h('total-ms')} ms, round trip ${roundTrip.toFixed(0)} ms`, false);
  }

  function showCost(h, planes, roundTrip) {
    const ms = (name) => (h(`${name}-ms`) === null ? '–' : `${h(`${name}-ms`)} ms`);
    $('cost-planes-count').textContent = String(planes.length);
    $('cost-planes').textContent = planes.length > 12
      ? `${planes.slice(0, 4).join(', ')}, …, ${planes.slice(-3).join(', ')}`
      : planes.join(', ');
    $('cost-planes').title = planes.join(', ');
    $('cost-size').textContent = h('size') || '';
    $('cost-decode').textContent = ms('decode');
    $('cost-featnet').textContent = ms('featnet');
    $('cost-planes-ms').textContent = ms('planes');
    $('cost-head').textContent = ms('head');
    $('cost-encode').textContent = ms('encode');
    $('cost-queue').textContent = ms('queue');
    $('cost-total').textContent = ms('total');
    $('cost-roundtrip').textContent = `${roundTrip.toFixed(1)} ms`;
    // σ's median and the share of the pixels with a disparity the bound kept
    const density = h('density');
    $('cost-density-row').hidden = density === null;
    if (density !== null) {
      $('cost-density').textContent = `${h('uncertainty-p50-px')} px · ${(100 * Number(density)).toFixed(1)} % kept`;
    }
    // what a latency budget did: its planes (and factor) against what was asked, predicted vs taken
    const budget = h('budget-ms');
    $('cost-budget-row').hidden = budget === null;
    if (budget !== null) {
      let t = `${budget} ms: ${h('planes-used')} of ${h('planes-asked')} planes`;
      if (h('upscale-asked') !== null) t += `, ${h('upscale')}× of ${h('upscale-asked')}×`;
      t += `; predicted ${h('predicted-ms')} ms, took ${h('actual-ms')} ms`;
      $('cost-budget').textContent = t;
    }
  }

  function showCaption(h, planes) {
    const cal = calibration();
    const m = h('mode');
    let text = '';
    if (m === 'binary') {
      text = `geo-fence at ${pxAndM(planes[0], cal)}: red is closer, blue farther (over the dimmed left view)`;
    } else if (m === 'quantized') {
      text = `${planes.length + 1} levels over ${planes.length} planes`;
    } else {
      const range = (h('range') || '').split(',');
      text = `${m} disparity over [${range.join(', ')}] px`;
    }
    if (h('cdf')) text += `; confidences read ${h('cdf')}`;
    if (Number(h('upscale')) > 1) text += `; the pair ran upsampled ${h('upscale')}×`;
    $('result-caption').textContent = text;
  }

  /// A float32 `.npy` of σ (px or metres) as a picture through the colour ramp (0 to the 95th
  /// percentile; pixels without a σ grey): [PNG blob, [lo, hi]].
  async function sigmaPicture(blob) {
    const buf = await blob.arrayBuffer();
    const bytes = new Uint8Array(buf);
    const headerLen = new DataView(buf).getUint16(8, true);
    const header = new TextDecoder().decode(bytes.slice(10, 10 + headerLen));
    const shape = /'shape': \((\d+), (\d+)\)/.exec(header);
    if (!shape || !header.includes("'<f4'")) throw new Error('the answer is not a float32 .npy');
    const [h, w] = [Number(shape[1]), Number(shape[2])];
    const v = new Float32Array(buf.slice(10 + headerLen, 10 + headerLen + 4 * w * h));
    const finite = Array.from(v).filter(Number.isFinite).sort((a, b) => a - b);
    const hi = finite.length ? Math.max(finite[Math.floor(0.95 * (finite.length - 1))], 1e-6) : 1;
    const c = el('canvas', { width: String(w), height: String(h) });
    const g = c.getContext('2d');
    const img = g.createImageData(w, h);
    for (let i = 0; i < w * h; i += 1) {
      const col = Number.isFinite(v[i]) ? ramp(v[i] / hi) : [128, 128, 128];
      img.data.set([col[0], col[1], col[2], 255], i * 4);
    }
    g.putImageData(img, 0, 0);
    const png = await new Promise((done) => c.toBlob(done, 'image/png'));
    return [png, [0, hi]];
  }

  function showSigmaLegend(shows, [lo, hi]) {
    const box = $('legend');
    box.replaceChildren();
    box.dataset.mode = mode();
    const unit = shows === 'uncertainty_m' ? 'm' : 'px';
    const c = el('canvas', { width: '256', height: '1' });
    const g = c.getContext('2d');
    const img = g.createImageData(256, 1);
    for (let i = 0; i < 256; i += 1) img.data.set([...ramp(i / 255), 255], i * 4);
    g.putImageData(img, 0, 0);
    const fmt = (x) => (unit === 'm' ? `${x.toFixed(3)} m` : `${x.toFixed(2)} px`);
    box.append(el('div', { class: 'title', text: `uncertainty σ (${unit}): 68 % of pixels are within 1σ of the truth` }),
      c, el('div', { class: 'scale' }, el('span', { text: fmt(lo) }), el('span', { text: fmt((lo + hi) / 2) }),
        el('span', { text: `${fmt(hi)} and above` })),
      swatch([128, 128, 128], 'no disparity (outside the range)'));
    $('result-caption').textContent = `${mode()}: each pixel's uncertainty σ`;
  }

  function colourBar(lo, hi, cal) {
    const c = el('canvas', { width: '256', height: '1' });
    const g = c.getContext('2d');
    const img = g.createImageData(256, 1);
    for (let i = 0; i < 256; i += 1) {
      const [r, gg, b] = ramp(i / 255);
      img.data.set([r, gg, b, 255], i * 4);
    }
    g.putImageData(img, 0, 0);
    const mid = (lo + hi) / 2;
    const label = (d) => (cal ? `${d.toFixed(1)} px · ${fmtM(metres(d, cal))}` : `${d.toFixed(1)} px`);
    const scale = el('div', { class: 'scale' },
      el('span', { text: label(lo) }), el('span', { text: label(mid) }), el('span', { text: label(hi) }));
    return [c, scale];
  }

  function swatch(colour, text) {
    const s = el('span', { class: 'swatch' });
    s.style.background = rgb(colour);
    return el('div', { class: 'item' }, s, el('span', { text }));
  }

  function showLegend(h, planes) {
    const box = $('legend');
    const cal = calibration();
    const m = h('mode');
    box.replaceChildren();
    box.dataset.mode = m || '';
    if (m === 'binary') {
      box.append(el('div', { class: 'title', text: 'geo-fence' }),
        swatch([255, 40, 40], `closer than ${pxAndM(planes[0], cal)}`),
        swatch([30, 70, 160], `farther than ${pxAndM(planes[0], cal)}`));
    } else if (m === 'quantized') {
      // level k of N: closer than k planes (level 0: farther than every plane); the server colours
      // level k at k / (number of planes) of its ramp
      box.append(el('div', { class: 'title', text: `levels (disparity${cal ? ', depth' : ''})` }));
      const n = planes.length;
      for (let k = n; k >= 0; k -= 1) {
        let text;
        if (k === 0) text = `below ${pxAndM(planes[0], cal)}: farther than every plane`;
        else if (k === n) text = `${pxAndM(planes[n - 1], cal)} and closer`;
        else text = `${planes[k - 1]}–${planes[k]} px${cal ? ` (${fmtM(metres(planes[k], cal))} – ${fmtM(metres(planes[k - 1], cal))})` : ''}`;
        box.append(swatch(ramp(k / Math.max(n, 1)), `level ${k}: ${text}`));
      }
    } else {
      const range = (h('color-range') || h('range') || '0,1').split(',').map(Number);
      box.append(el('div', { class: 'title', text: m === 'full' ? 'disparity (colour scale over what the scene spans)' : 'disparity inside the range' }),
        ...colourBar(range[0], range[1], cal));
      if (m === 'selective') {
        const r = (h('range') || '').split(',').map(Number);
        box.append(swatch([255, 255, 255], `closer than the range (above ${pxAndM(r[1], cal)})`),
          swatch([0, 0, 0], `farther than the range (below ${pxAndM(r[0], cal)})`));
      }
    }
  }

  function showDownloads() {
    const box = $('downloads');
    const cal = calibration();
    const m = mode();
    box.replaceChildren(...formatsOf(m)
      .filter((f) => !f.metric || cal)
      .map((f) => {
        const b = el('button', { type: 'button', 'data-format': f.format, text: label(m, f.format) });
        b.addEventListener('click', () => download(f.format, f.extension, b));
        return b;
      }));
  }

  /// Fetches the shown query in another format and saves it.
  async function download(format, ext, button) {
    if (!state.left || !state.right) return;
    const q = query(format);
    button.disabled = true;
    try {
      const r = await fetch(`/depth?${q}`, { method: 'POST', body: form() });
      if (!r.ok) {
        showError(await errorText(r));
        return;
      }
      const url = URL.createObjectURL(await r.blob());
      const a = el('a', { href: url, download: `${state.pairName || 'pair'}-${q.get('mode')}-${format}.${ext}` });
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60000);
    } catch (e) {
      showError(`The download failed: ${e.message}`);
    } finally {
      button.disabled = false;
    }
  }

  function history(seq, q, text, failed) {
    const shown = [...q.entries()].filter(([k]) => k !== 'format').map(([k, v]) => `${k}=${v}`).join('&');
    const li = el('li', { class: failed ? 'failed' : '', value: String(seq), text: `${shown}: ${text}` });
    const list = $('history');
    list.prepend(li);
    while (list.children.length > 30) list.lastElementChild.remove();
  }

  // ---------------------------------------------------------------- the pair

  function showViews() {
    for (const u of state.viewUrls) URL.revokeObjectURL(u);
    state.viewUrls = [state.left, state.right].map((b) => (b ? URL.createObjectURL(b) : ''));
    $('left-view').src = state.viewUrls[0];
    $('right-view').src = state.viewUrls[1];
  }

  async function pickSample(name) {
    const s = state.samples.find((x) => x.name === name);
    if (!s) return;
    try {
      const [l, r] = await Promise.all([s.left, s.right].map(async (u) => {
        const a = await fetch(u);
        if (!a.ok) throw new Error(await errorText(a));
        return a.blob();
      }));
      state.left = l;
      state.right = r;
      state.pairName = s.name;
      $('left-file').value = '';
      $('right-file').value = '';
      $('left-caption').textContent = `left (reference view): ${s.label}, ${s.width}×${s.height}`;
      $('right-caption').textContent = 'right';
      showViews();
      run();
    } catch (e) {
      showError(`The sample pair could not be loaded: ${e.message}`);
    }
  }

  function pickFile(side) {
    const file = $(`${side}-file`).files[0];
    if (!file) return;
    state[side] = file;
    state.pairName = (state.left && state.left.name ? state.left.name : 'pair').replace(/\.[^.]*$/, '');
    $('sample').value = '';
    $(`${side}-caption`).textContent = `${side}: ${file.name} (${(file.size / 1024).toFixed(0)} KB)`;
    showViews();
    // a pair of one uploaded view and one sample view is still a pair the user chose: send it and
    // let the API say what is wrong with it
    if (state.left && state.right) run();
  }

  // ---------------------------------------------------------------- start

  async function init() {
    for (const r of document.querySelectorAll('input[name=mode]')) {
      r.addEventListener('change', () => { showControls(); run(); });
    }
    $('fence').addEventListener('input', () => { showFence(); schedule(); });
    $('levels').addEventListener('input', () => { showLevels(); schedule(); });
    $('levels-top').addEventListener('input', () => { showLevels(); schedule(); });
    $('sel-min').addEventListener('input', (e) => { showRange(e.target); schedule(); });
    $('sel-max').addEventListener('input', (e) => { showRange(e.target); schedule(); });
    $('cdf').addEventListener('change', () => run());
    $('view').addEventListener('change', () => run());
    $('max-sigma').addEventListener('input', () => { showSigmaBound(); schedule(); });
    $('upscale').addEventListener('change', () => run());
    $('budget').addEventListener('change', () => run());
    for (const id of ['focal', 'baseline']) {
      $(id).addEventListener('change', () => { configureFence(); showRange(); showLevels(); showControls(); schedule(0); });
    }
    $('sample').addEventListener('change', (e) => pickSample(e.target.value));
    $('left-file').addEventListener('change', () => pickFile('left'));
    $('right-file').addEventListener('change', () => pickFile('right'));

    try {
      state.model = await getJson('/v1/model');
    } catch (e) {
      showError(`The model's description could not be read: ${e.message}`);
      return;
    }
    const m = state.model;
    $('model-info').textContent = `model ${m.name}, disparities up to ${m.max_disparity_px} px, on ${m.execution_provider} (${m.inference_precision})${m.onnxruntime && m.onnxruntime !== 'unknown' ? `, ONNX Runtime ${m.onnxruntime}` : ''}`;
    for (const r of document.querySelectorAll('input[name=mode]')) {
      if (!m.modes.includes(r.value)) {
        r.disabled = true;
        r.parentElement.title = 'this model does not serve this mode';
      }
    }
    configureFence(3 * m.binary.plane_step_px);
    configureRange();
    configureLevels();
    showSigmaBound();
    showControls();

    try {
      state.samples = (await getJson('/ui/samples')).samples;
    } catch (e) {
      state.samples = [];
      showError(`The sample pairs could not be listed: ${e.message}`);
    }
    for (const s of state.samples) {
      $('sample').append(el('option', { value: s.name, text: `${s.label} (${s.width}×${s.height})` }));
    }
    if (state.samples.length) {
      $('sample').value = state.samples[0].name;
      pickSample(state.samples[0].name);
    }
  }

  document.addEventListener('DOMContentLoaded', init);
})();
