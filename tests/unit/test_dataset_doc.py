"""docs/dataset.md's worked example is real: its Python block (a lab's own episodes through the writer) runs as
written, the folder passes `data verify`, `data info` describes it, and `mobilewam train` trains on it."""
import json
import os
import re

from jobs.cli import main as cli

DOC = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "docs",
                   "dataset.md")


def _example() -> str:
    text = open(DOC).read()
    section = text.split("## 4.", 1)[1].split("## 5.", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "section 4 of docs/dataset.md should hold exactly one python block"
    return blocks[0]


def test_the_guides_own_dataset_verifies_and_trains(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(_example(), DOC, "exec"), {"__name__": "doc_example"})
    ds = tmp_path / "my_dataset"
    assert cli(["data", "verify", str(ds)]) == 0
    assert json.loads(capsys.readouterr().out)["ok"]
    assert cli(["data", "info", str(ds), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["robot"], info["action_dim"], info["state_dim"]) == ("labbot", 7, 9)
    assert info["counts"]["episodes"] == 2 and info["counts"]["samples"] == 20  # 40 steps / stride 4, twice
    assert len(info["stats"]["actions"]["mean"]) == 7
    assert cli(["train", "--data", str(ds), "--out", str(tmp_path / "run"), "--config", "debug", "--max-steps", "1",
                "--set", "data.global_batch=2", "--set", "data.micro_batch=2"]) == 0
    assert (tmp_path / "run" / "deploy" / "model.safetensors").exists()
    assert cli(["data", "info", str(ds)]) == 0
    table = capsys.readouterr().out
    assert "| action dim (7) | mean | std | q01 | q99 |" in table and "| labbot_001 | 10 | 40 |" in table
