"""report.html as a reader sees it: Python-Markdown's rendering of report.md inside the report's page,
tables as <table> with every cell, plots embedded as data URIs, headings, code and links; on a run
directory written by hand, so no stage has to run."""

import base64
import json
from html.parser import HTMLParser

from PIL import Image

from vcrl.report import build_report, markdown_to_html


class Page(HTMLParser):
    """What a page shows: its title, headings, tables (rows of (tag, text) cells), images, captions,
    code spans, bold text and links."""

    def __init__(self, page: str):
        super().__init__()
        self.title, self.headings, self.tables, self.images = "", [], [], []
        self.captions, self.code, self.bold, self.links = [], [], [], []
        self.open: list[list] = []  # [tag, text] of the elements whose text is being collected
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag == "img":
            self.images.append(dict(attrs))
        elif tag == "a":
            self.links.append(dict(attrs)["href"])
        if tag in ("title", "h1", "h2", "h3", "td", "th", "figcaption", "code", "strong"):
            self.open.append([tag, ""])

    def handle_endtag(self, tag):
        if self.open and self.open[-1][0] == tag:
            _, text = self.open.pop()
            for outer in self.open:
                outer[1] += text
            if tag in ("td", "th"):
                self.tables[-1][-1].append((tag, text.strip()))
            elif tag == "title":
                self.title = text
            elif tag in ("h1", "h2", "h3"):
                self.headings.append((tag, text.strip()))
            else:
                {"figcaption": self.captions, "code": self.code, "strong": self.bold}[tag].append(text)

    def handle_data(self, data):
        if self.open:
            self.open[-1][1] += data


def minimal_run(directory):
    """A run directory with what `vcrl report` reads: pipeline.json, the PPO table, its plot, a recording."""
    directory.mkdir()
    config = {
        "name": "tiny",
        "description": "a hand-written run <b>not</b> markup & co",
        "seeds": 2,
        "record_points": 1992,
        "tasks": ["reaching", "pushing"],
        "vision_steps": 4000,
    }
    (directory / "pipeline.json").write_text(
        json.dumps(
            {
                "config": config,
                "device": "cpu",
                "scale": "tiny",
                "stage": "pipeline",
                "vcrl_version": "0.1.0",
                "stages": {
                    "ppo-numeric": {"seconds": 12.4, "status": "finished"},
                    "eval": {"seconds": 3.0, "status": "finished"},
                },
                "versions": {"torch": "2.4.0", "vcrl": "0.1.0"},
            }
        )
    )
    (directory / "eval" / "ppo").mkdir(parents=True)
    (directory / "eval" / "ppo" / "table.md").write_text(
        "| task | obs | seeds | mean distance (m) | random agent (m) |\n|---|---|---|---|---|\n"
        "| reaching | numeric | 2 | 0.122 ± 0.003 | 1.134 |\n| pushing | csrl | 2 | 0.612 ± 0.000 | 0.583 |\n"
    )
    Image.new("RGB", (8, 4), (200, 30, 30)).save(directory / "eval" / "ppo" / "learning_curves.png")
    (directory / "run.rrd").write_bytes(b"")
    return directory


def test_report_html_shows_the_reports_tables_plots_headings_and_code(tmp_path):
    run = minimal_run(tmp_path / "tiny")
    md_path, html_path = build_report(run)
    report, page = md_path.read_text(), Page(html_path.read_text())

    assert page.title == "vcrl report: tiny"
    assert page.headings[0] == ("h1", "vcrl run report: tiny")
    assert [text for tag, text in page.headings if tag == "h2"] == [
        "Results: PPO agents (thesis 5.1)",
        "Configuration",
        "Timings",
        "Rerun recording",
        "Package versions",
    ]
    assert page.bold == ["tiny"]  # Scale **tiny**
    # every markdown table is a <table>: a header row of <th>, then rows with one <td> per column
    assert len(page.tables) == report.count("\n|---") == 4
    for table in page.tables:
        assert {tag for tag, _ in table[0]} == {"th"}
        assert all(len(row) == len(table[0]) and {tag for tag, _ in row} == {"td"} for row in table[1:])
    ppo, configuration, timings, versions = page.tables
    assert [text for _, text in ppo[0]] == ["task", "obs", "seeds", "mean distance (m)", "random agent (m)"]
    assert [text for _, text in ppo[1]] == ["reaching", "numeric", "2", "0.122 ± 0.003", "1.134"]
    assert [[text for _, text in row] for row in configuration[1:]] == [
        ["seeds", "2"],
        ["record_points", "1,992"],
        ["tasks", "reaching, pushing"],
        ["vision_steps", "4,000"],
    ]
    assert [text for _, text in timings[-1]] == ["total", "", "15"]  # an empty cell stays a cell
    assert len(versions) == 3
    # the plot is embedded (the page needs no file beside it) as a figure with its caption
    assert len(page.images) == report.count("![") == 1
    image = page.images[0]
    assert image["src"].startswith("data:image/png;base64,") and image["alt"] == "learning curves"
    assert (
        base64.b64decode(image["src"].split(",", 1)[1]) == (run / "eval" / "ppo" / "learning_curves.png").read_bytes()
    )
    assert page.captions == ["learning curves"]
    assert page.code == [str(run / "run.rrd"), f"rerun {run / 'run.rrd'}"]
    # text from the run (its description) is text, not markup
    page_text = html_path.read_text()
    assert "a hand-written run &lt;b&gt;not&lt;/b&gt; markup &amp; co" in page_text and "<b>not</b>" not in page_text


def test_markdown_to_html_keeps_a_pipe_inside_code_in_its_cell_and_renders_links_and_lists(tmp_path):
    markdown = (
        "## Notes\n\nSee [the thesis](https://example.org/thesis.pdf) and `a < b`.\n\n"
        "| command | meaning |\n|---|---|\n| `sort | uniq` | one cell |\n| a \\| b | escaped pipe |\n\n"
        "- first\n- second\n\n![remote](https://example.org/plot.png)\n"
    )
    page = Page(markdown_to_html(markdown, tmp_path, "notes"))
    assert page.headings == [("h2", "Notes")]
    assert page.links == ["https://example.org/thesis.pdf"]
    assert [[text for _, text in row] for row in page.tables[0]] == [
        ["command", "meaning"],
        ["sort | uniq", "one cell"],
        ["a | b", "escaped pipe"],
    ]
    assert page.code == ["a < b", "sort | uniq"]
    assert "<li>first</li>" in markdown_to_html(markdown, tmp_path, "notes")
    assert page.images == [{"alt": "remote", "src": "https://example.org/plot.png"}]  # a URL is left as it is
