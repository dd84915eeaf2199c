// Render `dvc plots show --json` with Vega and Vega-Lite (no browser, no CDN) and report, per
// plot with a `smooth` param (DVC's linear template), whether its smoothed line draws and moves
// with the param: its path at the template's value and at 0.6, against the raw line's.
//   npm install vega@5 vega-lite@5          # in any folder; run node from there (NODE_PATH)
//   dvc plots show --json | node benchmarks/plots_render.js
const vega = require('vega');
const vl = require('vega-lite');

function linePaths(svg) {
  const out = [];
  for (const m of svg.matchAll(/<g class="mark-line role-mark ([^"]+)"[^>]*>(.*?)<\/g>/gs)) {
    out.push([m[1], (m[2].match(/d="([^"]+)"/) || [, ''])[1]]);
  }
  return out;
}

async function render(content) {
  const view = new vega.View(vega.parse(vl.compile(content).spec), {renderer: 'none'});
  return linePaths(await view.toSVG());
}

(async () => {
  const doc = JSON.parse(require('fs').readFileSync(0, 'utf8'));
  for (const [name, items] of Object.entries(doc.data || doc)) {
    for (const it of items) {
      if (it.type !== 'vega') continue;  // images
      const smooth = (it.content.params || []).find(p => p.name === 'smooth');
      if (!smooth) continue;
      const at = await render(it.content);
      smooth.value = 0.6;
      const moved = await render(it.content);
      const [smoothed, raw] = [moved[0] || ['', ''], moved[moved.length - 1] || ['', '']];
      console.log(`${name}: ${at.length} line marks; smoothed line ${smoothed[1] ? 'drawn' : 'EMPTY'}` +
                  `, moves with smooth: ${at[0] && smoothed[1] !== at[0][1] ? 'yes' : 'NO'}` +
                  `, differs from the raw line at 0.6: ${smoothed[1] !== raw[1] ? 'yes' : 'NO'}`);
    }
  }
})().catch(e => { console.error(e.message); process.exit(1); });
