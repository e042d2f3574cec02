// The Live page's charts: one plotly figure that stays mounted while its data changes.
//
// st.plotly_chart hashes the figure into the element's id, so every change of data remounted the chart:
// a full Plotly.newPlot each second (~40 ms for the reward chart, ~110 ms for the nine diagnostics panels
// in a software-rendered browser) and the user's zoom thrown away with the old plot. This module keeps
// one plot per component and hands new data to Plotly.react, which keeps the zoom (layout.uirevision).
// Streamlit calls the default export again only when the data string changed. A chart out of view is
// not drawn until it scrolls into view (then with the newest data).
//
// plotly.js is the copy inside the installed plotly package, served by this dashboard's own server
// (dashboard/live_plot.py), loaded once per page; nothing comes from the network.

function loadPlotly(url) {
  if (window.Plotly) return Promise.resolve(window.Plotly);
  if (!window.__ppoLabPlotly) {
    window.__ppoLabPlotly = new Promise((resolve, reject) => {
      const script = document.createElement("script");
      script.src = url;
      script.async = true;
      script.onload = () => resolve(window.Plotly);
      script.onerror = () => {
        window.__ppoLabPlotly = undefined; // let the next render try again
        reject(new Error(`could not load plotly.js from ${url}`));
      };
      document.head.appendChild(script);
    });
  }
  return window.__ppoLabPlotly;
}

function plotOf(parentElement, height) {
  let state = parentElement.__ppoLabPlot;
  if (!state) {
    const div = document.createElement("div");
    div.style.width = "100%";
    // Size, layout, style and paint containment: plotly.js measures text as it draws, and each measurement
    // forces a layout; contained, that layout stays inside this box instead of the whole Streamlit page.
    div.style.contain = "strict";
    parentElement.appendChild(div);
    state = { div, wanted: null, drawn: null, drawing: false, visible: false };
    // The column can change width without the window resizing (e.g. the sidebar folding away).
    state.resize = new ResizeObserver(() => {
      if (!state.drawn || !window.Plotly || div.clientWidth === state.width) return;
      state.width = div.clientWidth;
      window.Plotly.Plots.resize(div);
    });
    state.resize.observe(div);
    // A chart off screen (the diagnostics below the fold) is not drawn: each redraw costs the browser CPU
    // that a run training on the same machine needs. Scrolled into view, it draws the newest data at once.
    state.seen = new IntersectionObserver((entries) => {
      state.visible = entries[entries.length - 1].isIntersecting;
      draw(state);
    }, { rootMargin: "200px" });
    state.seen.observe(div);
    parentElement.__ppoLabPlot = state;
  }
  state.div.style.height = `${height}px`; // the space is taken before anything is drawn
  return state;
}

// The Replay page: a vertical cursor at the video's playback position (the chart's x axis is video
// seconds). Redrawn with Plotly.relayout at most ~12 times a second while playing, and on every seek.
const CURSOR_MS = 80;

const VIDEO_EVENTS = ["timeupdate", "seeked", "seeking", "play", "pause"];

function followVideo(state, selector) {
  if (state.follow) return;
  state.follow = { selector, video: null, last: -1, own: state.drawn.spec.ownShapes };
  const tick = () => moveCursor(state);
  const loop = () => {
    if (!state.div.isConnected) return; // the chart went away
    // Looked up every tick: the video element mounts on its own schedule, and a new replay replaces it.
    const video = document.querySelector(`${selector} video`);
    if (video !== state.follow.video) {
      for (const event of VIDEO_EVENTS) {
        state.follow.video?.removeEventListener(event, tick);
        video?.addEventListener(event, tick);
      }
      state.follow.video = video;
      state.follow.last = -1;
    }
    if (video && !video.paused) moveCursor(state);
    setTimeout(() => requestAnimationFrame(loop), CURSOR_MS);
  };
  loop();
}

function moveCursor(state) {
  const { video } = state.follow;
  if (!video || !state.drawn || !window.Plotly) return;
  const t = video.currentTime;
  if (Math.abs(t - state.follow.last) < 1e-3) return;
  state.follow.last = t;
  const cursor = { type: "line", xref: "x", yref: "paper", x0: t, x1: t, y0: 0, y1: 1,
                   line: { color: "#E45756", width: 1.5 } };
  // The whole list each time (the chart's own shapes, then the cursor): replacing one indexed shape
  // left a trail of cursors behind in this plotly.js.
  window.Plotly.relayout(state.div, { shapes: [...state.follow.own, cursor] });
  state.div.dataset.cursor = t.toFixed(3); // for people and tests reading the page
}

function mark(state) {
  // For people and tests reading the page: "pending" while the newest data is not drawn yet.
  state.div.dataset.livePlot = state.wanted === state.drawn ? "drawn" : "pending";
}

async function draw(state) {
  // One draw at a time, always of the newest data, and only while the chart can be seen.
  if (state.drawing || !state.visible || state.wanted === state.drawn) return;
  state.drawing = true;
  const wanted = state.wanted;
  const { spec } = wanted;
  try {
    const Plotly = await loadPlotly(spec.plotly_url);
    await Plotly.react(state.div, spec.figure.data, spec.figure.layout, spec.config);
    state.drawn = wanted;
    state.width = state.div.clientWidth;
    if (spec.follow_video) {
      followVideo(state, spec.follow_video);
      state.follow.own = spec.ownShapes;
      state.follow.last = -1;
      moveCursor(state); // Plotly.react dropped the cursor
    }
  } catch (error) {
    console.error("live plot:", error);
    return;
  } finally {
    state.drawing = false;
    mark(state);
  }
  draw(state); // newer data may have come while this one drew
}

export default function ({ data, parentElement }) {
  // Called on every rerun of the page's fragment, mostly with the same data as before: parse (a nine-panel
  // figure is hundreds of kB of JSON) only what is new.
  let state = parentElement.__ppoLabPlot;
  if (!state || !state.wanted || state.wanted.data !== data) {
    const spec = JSON.parse(data);
    state = plotOf(parentElement, spec.figure.layout.height);
    // The chart's own shapes, copied before plotly.js sees the layout: it keeps the object it is given and
    // relayout (the Replay cursor) changes it.
    spec.ownShapes = JSON.parse(JSON.stringify(spec.figure.layout.shapes || []));
    state.wanted = { data, spec };
  }
  mark(state);
  draw(state);
  return () => {
    // Runs before the next data arrives and when the element goes away; only the latter ends the plot.
    setTimeout(() => {
      if (state.div.isConnected) return;
      state.resize.disconnect();
      state.seen.disconnect();
      if (window.Plotly) window.Plotly.purge(state.div);
    }, 0);
  };
}
