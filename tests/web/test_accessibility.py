"""WCAG AA on every page, in the browser: the contrast of every visible text element's rendered
colours (HTML and the plots' SVG text) is at least 4.5:1 (3:1 for large text), and every interactive
element is reached by Tab with a visible focus style."""

from __future__ import annotations

import pytest

from .audit import CONTRAST_JS, INTERACTIVE_JS, contrast_failures, tab_through
from .test_browser import plot_data


def _pages(demo) -> list[str]:
    return ["/", f"/installations/{demo.joint}", f"/installations/{demo.joint}/trips/{demo.commissioning}",
            "/alarms?status=all", "/plan", "/upload", "/study", "/study/demo", "/installations/999999"]


def _load(w, url: str) -> None:
    w.page.goto(url)
    w.page.wait_for_load_state("networkidle")
    for div in w.page.query_selector_all("[data-plot]"):
        plot_data(w.page, div.get_attribute("id"))  # the plots' text is drawn


@pytest.mark.parametrize("who", ["a_admin", "a_viewer"])
def test_every_page_has_aa_contrast(new_page, demo, who):
    w = new_page(who)
    failures, checked = {}, 0
    for path in _pages(demo):
        _load(w, demo.url + path)
        found = contrast_failures(w.page)
        checked += len(w.page.evaluate(CONTRAST_JS))
        if found:
            failures[path] = found[:8]
    assert checked > 400  # text elements measured over the pages (HTML and the plots' SVG text)
    assert not failures, failures
    # the not-found page is one of them, and a viewer is shown the upload page's refusal
    w.errors = [e for e in w.errors if "status of 404" not in e and "status of 403" not in e]
    w.clean()


def test_sign_in_and_narrow_pages_have_aa_contrast(new_page, demo):
    w = new_page(None)
    _load(w, demo.url + "/login")
    assert not contrast_failures(w.page)
    w.page.fill("#key", "lm_000000000000_not-a-key")
    w.page.click("button[type=submit]")
    assert not contrast_failures(w.page)  # the error message too
    t = new_page("a_viewer", width=800, height=1100)
    _load(t, f"{demo.url}/installations/{demo.joint}")
    assert not contrast_failures(t.page)
    t.clean()


def test_the_audit_catches_low_contrast(new_page, demo):
    """The check itself: grey on white (2.3:1) fails, the same grey as a 24 px heading passes only 3:1."""
    w = new_page("a_viewer")
    _load(w, demo.url + "/alarms")
    w.page.evaluate("""() => { const m = document.querySelector('main');
        m.insertAdjacentHTML('beforeend', '<p id="pale" style="color:#999">pale</p>' +
          '<p id="big" style="color:#767676;font-size:24px">big grey</p>' +
          '<div style="background:#14304f"><span id="dark" style="color:#2b5580">dark on dark</span></div>'); }""")
    bad = {f["text"] for f in contrast_failures(w.page)}
    assert bad == {"pale", "dark on dark"}
    w.clean()


def test_every_interactive_element_is_reached_by_tab_with_a_visible_focus(new_page, demo):
    w = new_page("a_admin")  # the admin's pages have the most controls (forms, ticks, buttons)
    missing, invisible = {}, {}
    for path in _pages(demo)[:-1]:
        _load(w, demo.url + path)
        wanted = w.page.evaluate(INTERACTIVE_JS)
        seen = tab_through(w.page)
        got = {f["html"] for f in seen}
        if set(wanted) - got:
            missing[path] = sorted(set(wanted) - got)[:5]
        bad = [f for f in seen if not f["visible"]]
        if bad:
            invisible[path] = bad[:5]
        assert seen and "skip" in seen[0]["html"], path  # the first Tab offers to skip the navigation
    assert not missing, missing
    assert not invisible, invisible
    w.clean()
