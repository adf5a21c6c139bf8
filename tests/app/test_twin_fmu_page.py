"""The installation page shows the twin FMU's checks: their stage while they run, then the verdict."""

import base64

import pytest

pytest.importorskip("fmpy")

from tests.app.test_twin_fmu import _put  # noqa: E402


def test_installation_page_shows_fmu_checks(client, keys, installation, worker, tmp_path):
    from liftcore.fmi import export

    path = export.export_fmu(tmp_path / "twin.fmu", "twin", "test-bench", start_height=0.35, kind="cs").path
    url = f"/api/v1/installations/{installation['id']}/twin-fmu"
    r = client.put(url, json={"fmu_base64": base64.b64encode(path.read_bytes()).decode()}, headers=keys["a_admin"])
    assert r.status_code == 202
    assert client.post("/login", data={"key": keys["a_viewer"]["X-API-Key"]}, follow_redirects=False).status_code == 303
    page = client.get(f"/installations/{installation['id']}").text
    assert "Twin FMU checks" in page and "queued" in page
    assert worker.drain() == 1
    page = client.get(f"/installations/{installation['id']}").text
    assert "passed, twin FMU v1" in page
    refused = _put(client, worker, url, {"fmu_base64": base64.b64encode(path.read_bytes()).decode(),
                                         "mapping": {"outputs": {"z_cabin": "nope"}}}, keys["a_admin"])
    assert refused["verdict"] == "refused"
    page = client.get(f"/installations/{installation['id']}").text
    assert "refused (" in page and "no such variable" in page and "passed, twin FMU v1" in page
