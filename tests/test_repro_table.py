"""tools/repro_table.py: issue 6's table from reproduction folders, blanks (never numbers) for
missing parts, named corrupt files."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tools"))
import repro_table  # noqa: E402


def _write(path, doc):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(doc if isinstance(doc, str) else json.dumps(doc))


def _results(agent, sr, ne, n=1000):
    return {"agent": agent, "split": "unseen", "episodes": n,
            "summary": {"overall": {"success": sr, "oracle_success": sr + 0.01, "spl": sr * 0.9,
                                    "progress": 0.5, "ne": ne, "episodes": n}}}


def test_rows_per_agent_with_the_source_row_first_and_blanks_named(tmp_path, capsys):
    run = tmp_path / "r869"
    _write(str(run / "gen_train" / "stats.json"), {"episodes": 869})
    _write(str(run / "train" / "confusion.json"), {"accuracy": 0.625, "loss": 0.9})
    _write(str(run / "eval_forward" / "results.json"), _results("forward", 0.017, 6.42))
    _write(str(run / "eval_navigator" / "results.json"), _results("navigator", 0.2, 4.0))
    os.makedirs(run / "eval_random")  # killed before it wrote results
    assert repro_table.main([str(run)]) == 0
    doc = json.load(open(run / "table.json"))
    rows = doc["rows"]
    assert [r["agent"] for r in rows] == ["navigator", "navigator", "forward"]
    assert rows[0]["run"] == "source work (reported)" and rows[0]["val_accuracy"] == 0.7038
    nav, fwd = rows[1], rows[2]
    assert nav["train_episodes"] == 869 and nav["val_accuracy"] == 0.625 and nav["success"] == 0.2
    assert fwd["val_accuracy"] is None and fwd["ne"] == 6.42 and fwd["eval_episodes"] == 1000
    assert doc["missing"] == [str(run / "eval_random" / "results.json")]
    md = open(run / "table.md").read()
    assert "| r869 | 869 | navigator | 1000 | unseen | 0.625 | 0.200 | 0.210 | 0.180 | 0.500 | 4.000 |" in md
    assert "Not found (blank cells): " + str(run / "eval_random" / "results.json") in md
    assert capsys.readouterr().out == md  # printed as written


def test_missing_folder_and_corrupt_json_are_named(tmp_path, capsys):
    assert repro_table.main([str(tmp_path / "nope")]) == 2
    assert "nope: no such folder" in capsys.readouterr().err
    run = tmp_path / "r"
    _write(str(run / "eval_oracle" / "results.json"), '{"summary": ')
    assert repro_table.main([str(run)]) == 2
    assert "eval_oracle/results.json: not valid JSON" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not valid JSON"):
        repro_table.table([str(run)])
