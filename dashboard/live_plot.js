// The Live page's charts: one plotly figure that stays mounted while its data changes.
//
// st.plotly_chart hashes the figure into the element's id, so every change of data remounted the chart:
// a full Plotly.newPlot each second (~40 ms for the reward chart, ~110 ms for the nine diagnostics panels
// in a software-rendered browser) and the user's zoom thrown away with the old plot. This module keeps
// one plot per component and hands new data to Plotly.react, which keeps the zoom (layout.uirevision).
// Streamlit calls the default export again only when the data string changed.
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
    state = { div, drawn: null, turn: 0 };
    // The column can change width without the window resizing (e.g. the sidebar folding away).
    state.resize = new ResizeObserver(() => {
      if (!state.drawn || !window.Plotly || div.clientWidth === state.width) return;
      state.width = div.clientWidth;
      window.Plotly.Plots.resize(div);
    });
    state.resize.observe(div);
    parentElement.__ppoLabPlot = state;
  }
  state.div.style.height = `${height}px`; // the space is taken before plotly.js has loaded
  return state;
}

export default async function ({ data, parentElement }) {
  const spec = JSON.parse(data);
  const state = plotOf(parentElement, spec.figure.layout.height);
  const turn = ++state.turn;
  const cleanup = () => {
    // Runs before the next data arrives and when the element goes away; only the latter ends the plot.
    setTimeout(() => {
      if (state.div.isConnected) return;
      state.resize.disconnect();
      if (window.Plotly) window.Plotly.purge(state.div);
    }, 0);
  };
  if (state.drawn === data) return cleanup;
  const Plotly = await loadPlotly(spec.plotly_url);
  if (turn !== state.turn) return cleanup; // newer data came while plotly.js loaded: that render draws
  await Plotly.react(state.div, spec.figure.data, spec.figure.layout, spec.config);
  state.drawn = data;
  state.width = state.div.clientWidth;
  return cleanup;
}
