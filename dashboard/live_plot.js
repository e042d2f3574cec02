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
  const spec = JSON.parse(data);
  const state = plotOf(parentElement, spec.figure.layout.height);
  if (!state.wanted || state.wanted.data !== data) state.wanted = { data, spec };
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
