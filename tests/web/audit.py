"""Accessibility audits run in the page: WCAG 2.1 AA text contrast of the rendered computed styles,
and keyboard reachability with a visible focus style."""

from __future__ import annotations

#: Every visible element with its own text (HTML, and the plots' SVG text): its colour against the
#: background it is drawn on (the nearest ancestor's opaque background, with translucent ones
#: composited on top, and the element's opacity), the contrast ratio (WCAG 2.1 relative luminance)
#: and whether the text is large (>= 24 px, or >= 18.66 px bold: 3:1 suffices).
CONTRAST_JS = r"""
() => {
  function parse(c) {
    const m = c.match(/rgba?\(([^)]+)\)/);
    if (!m) return null;
    const p = m[1].split(/[ ,\/]+/).filter(Boolean).map(Number);
    return [p[0], p[1], p[2], p.length > 3 ? p[3] : 1];
  }
  function over(top, bottom) {  // top composited over an opaque bottom
    const a = top[3];
    return [0, 1, 2].map(i => top[i] * a + bottom[i] * (1 - a)).concat([1]);
  }
  function lum(c) {
    const f = c.slice(0, 3).map(v => { v /= 255; return v <= 0.03928 ? v / 12.92 : Math.pow((v + 0.055) / 1.055, 2.4); });
    return 0.2126 * f[0] + 0.7152 * f[1] + 0.0722 * f[2];
  }
  function background(el) {
    const layers = [];
    for (let e = el; e; e = e.parentElement) {
      const b = parse(getComputedStyle(e).backgroundColor);
      if (b && b[3] > 0) { layers.push(b); if (b[3] >= 1) break; }
    }
    let bg = [255, 255, 255, 1];
    for (let i = layers.length - 1; i >= 0; i--) bg = over(layers[i], bg);
    return bg;
  }
  function opacity(el) {
    let o = 1;
    for (let e = el; e; e = e.parentElement) o *= Number(getComputedStyle(e).opacity);
    return o;
  }
  const out = [];
  const all = document.querySelectorAll("body *");
  for (const el of all) {
    const own = Array.from(el.childNodes).filter(n => n.nodeType === 3 && n.textContent.trim()).map(n => n.textContent.trim()).join(" ");
    if (!own) continue;
    if (el.closest("script, style, noscript, option, .modebar-container")) continue;
    const st = getComputedStyle(el);
    if (st.visibility === "hidden" || st.display === "none") continue;
    const r = el.getBoundingClientRect();
    if (r.width < 1 || r.height < 1) continue;
    if (el.closest(".skip") && document.activeElement !== el) continue;  // off-screen until focused
    const svg = el instanceof SVGElement;
    let fg = parse(svg ? st.fill : st.color);
    if (!fg) continue;
    const bg = background(el);
    fg = over([fg[0], fg[1], fg[2], fg[3] * opacity(el) * (svg ? Number(st.fillOpacity || 1) : 1)], bg);
    const l1 = lum(fg), l2 = lum(bg);
    const ratio = (Math.max(l1, l2) + 0.05) / (Math.min(l1, l2) + 0.05);
    const size = parseFloat(st.fontSize), bold = Number(st.fontWeight) >= 700 || st.fontWeight === "bold";
    out.push({text: own.slice(0, 60), tag: el.tagName.toLowerCase(), cls: String(el.className.baseVal ?? el.className),
              ratio: Math.round(ratio * 100) / 100, large: size >= 24 || (size >= 18.66 && bold),
              fg: st.color, bg: "rgb(" + bg.slice(0, 3).map(Math.round).join(",") + ")"});
  }
  return out;
}
"""


def contrast_failures(page) -> list[dict]:
    """The text elements of the page below WCAG AA: 4.5:1, or 3:1 for large text."""
    return [t for t in page.evaluate(CONTRAST_JS) if t["ratio"] < (3.0 if t["large"] else 4.5)]


#: Interactive elements a keyboard user must reach (visible, enabled, not inside a plot's own toolbar)
INTERACTIVE_JS = r"""
() => Array.from(document.querySelectorAll("a[href], button, input, select, textarea, summary, [tabindex]"))
  .filter(e => !e.disabled && e.tabIndex >= 0 && e.type !== "hidden" && !e.closest(".modebar-container")
          && !(e.tagName !== "SUMMARY" && e.closest("details:not([open])"))  /* folded away until opened */
          && (e.getBoundingClientRect().width > 0 || e.classList.contains("skip"))
          && getComputedStyle(e).visibility !== "hidden")
  .map(e => e.outerHTML.slice(0, 80))
"""

#: The focused element: its markup, and whether its focus is visible (an outline or a box shadow
#: that differs from the unfocused style)
FOCUSED_JS = r"""
() => {
  const e = document.activeElement;
  if (!e || e === document.body) return null;
  const st = getComputedStyle(e);
  const outline = st.outlineStyle !== "none" && parseFloat(st.outlineWidth) >= 2;
  const shadow = st.boxShadow && st.boxShadow !== "none";
  let shown = 1;  // an element in a faded-out toolbar is focused unseen
  for (let x = e; x; x = x.parentElement) shown *= Number(getComputedStyle(x).opacity);
  return {html: e.outerHTML.slice(0, 80), visible: (outline || shadow) && shown > 0.5, opacity: shown,
          matches: e.matches(":focus-visible"), outline: st.outlineStyle + " " + st.outlineWidth + " " + st.outlineColor};
}
"""


def tab_through(page, limit: int = 400) -> list[dict]:
    """Press Tab from the top of the page until focus comes back round; the focused elements in order."""
    page.evaluate("() => { document.activeElement && document.activeElement.blur(); window.scrollTo(0, 0); }")
    seen: list[dict] = []
    for _ in range(limit):
        page.keyboard.press("Tab")
        f = page.evaluate(FOCUSED_JS)
        if f is None or (seen and f["html"] == seen[0]["html"]):
            break
        seen.append(f)
    return seen
