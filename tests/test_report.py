"""optcal report: one self-contained HTML page; its tables equal the design, its images are PNG."""

import base64
import json
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser

import numpy as np
import pytest

from optcal.cli import main
from optcal.doe import design, select_size
from optcal.report import design_report, load_design

PNG = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """Tables (id -> rows of cell texts) and image sources of a page."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self.external = {}, [], []
        self._table = self._row = self._cell = None
        self._count = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._count += 1
            self._table = a.get("id", f"table{self._count}")
            self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""
        elif tag == "img":
            self.images.append(a["src"])
        if tag in ("script", "link") or (tag == "img" and not a["src"].startswith("data:")):
            self.external.append(tag)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def _parse(text):
    page = _Page()
    page.feed(text)
    return page


@pytest.fixture(scope="module")
def design3(p3, tmp_path_factory):
    """A small design JSON as `optcal design` writes it."""
    path = tmp_path_factory.mktemp("design") / "d.json"
    assert main(["design", "paper_3dof", "--n-poses", "6", "--method", "detmax-o1", "--tries", "1", "--quiet",
                 "--out", str(path)]) == 0
    return path


def test_report_tables_equal_the_design(p3, design3, tmp_path, capsys):
    out = tmp_path / "report.html"
    capsys.readouterr()
    assert main(["report", "paper_3dof", "--design", str(design3), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    data = json.loads(design3.read_text())
    page = _parse(out.read_text())
    assert page.external == []  # self-contained: no scripts, style sheets or linked images
    rows = page.tables["configurations"]
    assert rows[0] == ["#", "q1 [°]", "q2 [°]", "q3 [°]"]
    body = np.array([[float(c) for c in r[1:]] for r in rows[1:]])
    np.testing.assert_allclose(body, data["configurations_deg"], atol=5e-4)  # printed to 3 decimals
    assert [r[0] for r in rows[1:]] == [str(i) for i in range(1, 7)]
    # indices: recomputed from the configurations (direct SVD here), and agreeing with the file
    s = np.linalg.svd(p3.model.stacked_jacobian(np.radians(data["configurations_deg"]), p3.model.nominal),
                      compute_uv=False)
    table = next(t for t in page.tables.values() if t[0][:2] == ["index", "value"])
    values = {r[0]: r for r in table[1:]}
    assert float(values["O3"][1]) == pytest.approx(s.min(), rel=1e-5)
    assert float(values["O1"][1]) == pytest.approx(np.exp(np.log(s).mean()) / np.sqrt(6), rel=1e-5)
    assert all(values[k][3] == "✓" for k in ("O1", "O2", "O3", "O4", "O5"))
    # the certificate's bound is shown
    text = out.read_text()
    assert f"{data['certificate']['O3_upper']:.6g}" in text
    # every image is an embedded PNG
    assert len(page.images) >= 1
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == PNG


def test_report_from_a_csv_and_a_size_curve(p3, tmp_path):
    q = p3.candidates()[[5, 300, 700, 1100, 1500]]
    csv = tmp_path / "q.csv"
    from optcal.io import write_configurations_csv

    write_configurations_csv(csv, p3, q)
    page = _parse(design_report(p3, csv))
    assert len(page.tables["configurations"]) == 6
    assert "no certificate" in design_report(p3, csv, figures=False)
    # a design dict carrying size-selection curves gets the size figure too
    size = select_size(p3, n_sets=2, rng=0).to_dict()
    meta = {"problem": "paper_3dof", "configurations_deg": np.degrees(q).tolist(), "size_selection": size}
    page = _parse(design_report(p3, meta))
    assert len(page.images) == 2 and "Size selection" in design_report(p3, meta)


def test_report_with_size_curves_from_optcal_size(design3, tmp_path, capsys):
    size_json = tmp_path / "size.json"
    assert main(["size", "paper_3dof", "--sets", "2", "--json"]) == 0
    size_json.write_text(capsys.readouterr().out)
    out = tmp_path / "r.html"
    assert main(["report", "paper_3dof", "--design", str(design3), "--size", str(size_json), "--out", str(out)]) == 0
    page = _parse(out.read_text())
    assert len(page.images) == 2
    for src in page.images:
        assert base64.b64decode(src.split(",", 1)[1])[:8] == PNG
    # bad size files: one line, exit 2, nothing written
    out.unlink()
    capsys.readouterr()
    for content, message in (('{"sizes": [1, 2], "O1_mean": [1], "O3_mean": [1, 2]}', "same length"),
                             ('{"problem": "paper_4dof", "sizes": [1], "O1_mean": [1], "O3_mean": [1]}',
                              "made for problem 'paper_4dof'"), ("[1]", "JSON object")):
        size_json.write_text(content)
        assert main(["report", "paper_3dof", "--design", str(design3), "--size", str(size_json), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
        assert not out.exists()


def test_report_flags_stored_indices_that_differ(p3):
    q = p3.candidates()[[5, 300, 700, 1100, 1500]]
    meta = {"configurations_deg": np.degrees(q).tolist(), "indices": {"O1": 0.5, "O3": 9.0}, "O1_min": 10.0}
    html = design_report(p3, meta, figures=False)
    assert html.count("differs") == 2 and "violated" in html


@pytest.mark.parametrize("content, message", [
    ("{not json", "not valid JSON"),
    ('{"problem": "paper_4dof", "configurations_deg": [[0, 0, 0, 0]]}', "made for problem 'paper_4dof'"),
    ('{"configurations_deg": [[0, 0]]}', "3 angles per configuration"),
    ('{"configurations_deg": [[0, 0, 500]]}', "limit"),
    ('{"configurations_deg": [[0, 0, 0]], "indices": [1, 2]}', "'indices' must be an object"),
    ('{"configurations_deg": [[0, 0, 0]], "indices": {"O1": "x"}}', "indices.O1 must be a number"),
    ('{"configurations_deg": [[0, 0, 0]]}', "fewer than the 12 parameters"),
])
def test_bad_design_one_line_exit_2_nothing_written(tmp_path, capsys, content, message):
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    out = tmp_path / "r.html"
    assert main(["report", "paper_3dof", "--design", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def test_missing_design_or_output_directory(design3, tmp_path, capsys):
    assert main(["report", "paper_3dof", "--design", str(tmp_path / "none.json"), "--out", str(tmp_path / "r.html")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["report", "paper_3dof", "--design", str(design3), "--out", str(tmp_path / "no" / "r.html")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_load_design_from_a_result_object(p3):
    r = design(p3, 5, method="random", rng=0, certificate="none")
    Q, meta = load_design(p3, r)
    np.testing.assert_array_equal(Q, r.Q)
    assert meta["method"] == "random"


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_report_opens_in_headless_chromium(design3, tmp_path):
    """The page renders in a browser: the screenshot has the window's size and is not blank."""
    from matplotlib.image import imread

    page, png = tmp_path / "report.html", tmp_path / "shot.png"
    assert main(["report", "paper_3dof", "--design", str(design3), "--out", str(page)]) == 0
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                        "--disable-background-networking", "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={profile}", "--window-size=1000,1400", f"--screenshot={png}",
                        page.resolve().as_uri()], check=True, capture_output=True, timeout=120)
    img = imread(png)
    assert img.shape[:2] == (1400, 1000)
    ink = (img[..., :3].mean(axis=2) < 0.5).mean()  # dark pixels: text, table lines, the robot
    assert ink > 0.005
