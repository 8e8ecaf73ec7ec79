"""report.html of every run: its numbers against the run's own files, the evaluation section with ground truth,
and the page in a real browser (headless Chromium: loads, no console errors, every image decodes, not blank)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from vslam.outputs import read_frame_log

PROBE = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push(String(e.message || 'resource failed to load')), true);
const __err = console.error;
console.error = (...a) => { window.__errors.push('console.error: ' + a.join(' ')); __err(...a); };
window.addEventListener('load', () => {
  const imgs = Array.from(document.images);
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 0 && i.naturalHeight > 0).length;
  const nav = performance.getEntriesByType('navigation')[0];
  const out = document.createElement('pre');
  out.id = 'vslam-probe';
  out.textContent = JSON.stringify({images: imgs.length, decoded: ok, errors: window.__errors,
                                    load_ms: nav ? nav.loadEventStart : -1});
  document.body.appendChild(out);
});
</script>"""


def _chromium() -> str:
    """The headless browser, or skip with how to install it."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if exe is None:
        pytest.skip("Chromium not installed (Debian/Ubuntu: sudo apt-get install -y chromium); the browser check of "
                    "report.html needs it")
    return exe


def browser_check(page, tmp_path) -> tuple[dict, str]:
    """(probe result, Chromium's stderr) for `page` loaded in headless Chromium with the probe script injected: how
    many images, how many decoded, the errors (error events and console.error), the load time in ms."""
    html = page.read_text()
    probed = tmp_path / f"probed_{page.name}"
    probed.write_text(html.replace('<meta charset="utf-8">', '<meta charset="utf-8">' + PROBE, 1))
    res = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                          "--v=0", "--dump-dom", probed.resolve().as_uri()],
                         capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="vslam-probe">([^<]*)</pre>', res.stdout)
    assert m is not None, f"the page's load handler did not run; Chromium said: {res.stderr[-2000:]}"
    return json.loads(m.group(1).replace("&quot;", '"')), res.stderr


def console_errors(stderr: str) -> list[str]:
    """Chromium's own log lines of console messages at error level (beside the probe's list)."""
    return [ln for ln in stderr.splitlines() if "CONSOLE" in ln and ("ERROR" in ln or "Uncaught" in ln)]


def test_report_numbers_come_from_the_run(sample_run_40):
    _, s = sample_run_40
    out = s.out_dir
    page = (out / "report.html").read_text()
    summary = json.loads((out / "summary.json").read_text())
    frames = read_frame_log(out / "frames.csv")
    assert "metrics.json" not in {p.name for p in out.iterdir()}  # a run without evaluation still gets the report
    assert "Evaluation against the ground truth" not in page
    kf = int((frames["keyframe"] > 0).sum())
    assert kf == summary["keyframes"] == len(summary["keyframe_frames"])
    assert f"<td>keyframes</td><td>{kf} (" in page
    assert f"<td>frames</td><td>{len(frames['frame'])}</td>" in page
    lost = int((frames["status"] == "lost").sum())
    assert f"<td>lost frames</td><td>{lost}" in page
    assert len(re.findall(r'<img alt="[^"]+" src="data:image/png;base64,', page)) == 2  # top view, per frame


def test_stage_columns_are_parts_of_the_frame_time(sample_run_40):
    _, s = sample_run_40
    frames = read_frame_log(s.out_dir / "frames.csv")
    timing = json.loads((s.out_dir / "timing.json").read_text())
    stages = [c for c in frames if c.endswith("_ms") and c not in ("frame_ms", "loop_ms")]
    assert {f"{k}_ms" for k in timing["stages"]} == set(stages)
    total = np.sum([frames[c] for c in stages], axis=0)
    # The stages are laps of one timer inside the frame: their sum cannot exceed the frame (2 decimals each).
    assert np.all(total <= frames["frame_ms"] + 0.01 * (len(stages) + 1))
    assert np.all(total > 0)
    for k, st in timing["stages"].items():
        assert abs(np.median(frames[f"{k}_ms"]) - st["median_ms"]) < 0.01


def test_report_with_ground_truth_has_the_evaluation(sample_run_40, tmp_path):
    from vslam.outputs import write_metrics
    from vslam.trajectory.io import read_kitti
    from vslam.viz.run_report import write_run_report

    seq, s = sample_run_40
    run = tmp_path / "run"
    shutil.copytree(s.out_dir, run)
    traj = read_kitti(run / "trajectory.kitti.txt", seq.timestamps()[:40])
    metrics, _ = write_metrics(seq.ground_truth, traj, run, {})
    page = write_run_report(run).read_text()
    assert "Evaluation against the ground truth" in page
    assert f"<td>{metrics['ape']['rmse']:.6g}</td>" in page
    assert len(re.findall(r'<img alt="[^"]+" src="data:image/png;base64,', page)) >= 5  # + the evaluator's plots


def test_cli_report_rebuilds_the_page(sample_run_40, tmp_path, capsys):
    from vslam.cli import main

    run = tmp_path / "run"
    shutil.copytree(sample_run_40[1].out_dir, run)
    (run / "report.html").unlink()
    assert main(["report", str(run)]) == 0
    assert (run / "report.html").is_file()
    assert main(["report", str(tmp_path / "nothing")]) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_report_in_headless_chromium(sample_run_40, tmp_path):
    import cv2

    page = sample_run_40[1].out_dir / "report.html"
    probe, stderr = browser_check(page, tmp_path)
    assert probe["images"] >= 2 and probe["decoded"] == probe["images"], probe
    assert probe["errors"] == [] and console_errors(stderr) == [], probe
    shot = tmp_path / "shot.png"
    subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    "--window-size=1100,2400", f"--screenshot={shot}", page.resolve().as_uri()],
                   capture_output=True, timeout=120, check=True)
    img = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape[0] >= 2000
    assert np.mean(img < 200) > 0.01 and img.std() > 15  # text and figures, not a blank page


def test_browser_check_catches_a_broken_image(sample_run_40, tmp_path):
    page = (sample_run_40[1].out_dir / "report.html").read_text()
    broken = tmp_path / "broken.html"
    # Cut the first image's data short: that PNG no longer decodes and the page logs a resource error.
    start = page.index("base64,") + len("base64,")
    broken.write_text(page[:start] + "iVBORw0KGgoAAAANSUhEUgAA" + page[page.index('"', start):])
    probe, _ = browser_check(broken, tmp_path)
    assert probe["decoded"] == probe["images"] - 1
    assert probe["errors"]


def test_report_shows_loops_kept_and_rejected_and_lost_frames(sample_run_40, tmp_path):
    """Loops and a lost frame written into a copy of the run's files: the page reports them as the files say."""
    from vslam.viz.run_report import write_run_report

    run = tmp_path / "run"
    shutil.copytree(sample_run_40[1].out_dir, run)
    summary = json.loads((run / "summary.json").read_text())
    kf = summary["keyframe_frames"]
    summary["loops"] = [
        {"kf_i": 0, "kf_j": len(kf) - 1, "frame_i": kf[0], "frame_j": kf[-1], "inliers": 300, "score": 0.9,
         "weight": 0.97},
        {"kf_i": 1, "kf_j": len(kf) - 2, "frame_i": kf[1], "frame_j": kf[-2], "inliers": 40, "score": 0.3,
         "weight": 0.02},
    ]
    summary["n_loops"], summary["n_loops_accepted"] = 2, 1
    summary["lost_frames"], summary["n_lost"] = [7, 8, 9, 20], 4
    (run / "summary.json").write_text(json.dumps(summary))
    page = write_run_report(run).read_text()
    assert "2 loop edges closed, 1 kept by the robust kernel, 1 rejected" in page
    assert page.count("<td>kept</td>") == 1 and page.count("<td>rejected</td>") == 1
    assert "Tracking failed on 4 frames" in page
    assert "<td>lost frames</td><td>4: 7-9, 20</td>" in page


def _without_file_list(page: str) -> str:
    """The page without its closing list of the folder's files (which names report.html once it exists)."""
    return re.sub(r"<p>Files: [^<]*</p>", "", page)


def test_report_child_writes_the_pages_the_process_would(sample_run_40, tmp_path):
    import warnings

    from vslam import child_start
    from vslam.evaluation import evaluate, write_results
    from vslam.viz.report_child import in_report_child, write_report
    from vslam.viz.run_report import write_run_report

    seq, summary = sample_run_40
    run = tmp_path / "run"
    shutil.copytree(summary.out_dir, run)
    (run / "report.html").unlink()
    gt = seq.ground_truth.subset(np.arange(len(summary.trajectory)))
    metrics = evaluate(gt, summary.trajectory, align="se3")
    child_start.start_report_child_early()
    child = child_start.report_child(wait=120)  # its imports done
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a failed child would warn and fall back
            assert write_report(run) == run / "report.html"
            by_child = in_report_child("write_results", tmp_path / "ev_child", gt, summary.trajectory, metrics)
        assert child_start.report_child() is child  # one child serves every request
    finally:
        child_start.discard_early_children()
    assert child.wait(timeout=60) == 0  # it exits at the end of its input
    page = (run / "report.html").read_text()
    assert _without_file_list(page) == _without_file_list(write_run_report(run).read_text())
    in_process = write_results(tmp_path / "ev_here", gt, summary.trajectory, metrics)
    assert sorted(p.name for p in by_child.values()) == sorted(p.name for p in in_process.values())
    assert (tmp_path / "ev_child" / "metrics.json").read_text() == in_process["metrics"].read_text()


def test_report_falls_back_in_process_when_the_child_died(sample_run_40, tmp_path):
    from vslam import child_start
    from vslam.viz.report_child import write_report

    run = tmp_path / "run"
    shutil.copytree(sample_run_40[1].out_dir, run)
    (run / "report.html").unlink()
    child_start.start_report_child_early()
    child = child_start.report_child(wait=120)
    child.kill()
    child.wait()
    child.poll = lambda: None  # not yet noticed: the request itself fails
    with pytest.warns(UserWarning, match="report child process failed"):
        assert write_report(run) == run / "report.html"
    assert "<h1>vslam run" in (run / "report.html").read_text()
    assert child_start.report_child() is None  # later requests run in-process


def test_report_child_not_ready_is_dropped_without_waiting(sample_run_40, tmp_path):
    import warnings

    from vslam import child_start
    from vslam.viz.report_child import write_report

    run = tmp_path / "run"
    shutil.copytree(sample_run_40[1].out_dir, run)
    child_start.start_report_child_early()
    child = child_start._report[0]
    child.send_signal(19)  # SIGSTOP: a child starved of CPU, its imports not done
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no failure: the page is simply drawn here
            assert write_report(run) == run / "report.html"
        assert child_start.report_child() is None
    finally:
        child.kill()
        child.wait()
