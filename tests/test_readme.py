"""The README's TorchRL composition example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(tmp_path, monkeypatch, capsys):
    text = README.read_text()
    block = re.search(r"<!-- example:start -->\n```python\n(.*?)```\n<!-- example:end -->", text, re.S)
    assert block, "README lost its example block"
    monkeypatch.chdir(tmp_path)
    exec(compile(block.group(1), "README example", "exec"), {})
    out = [line for line in capsys.readouterr().out.splitlines() if line.startswith("torch.Size")]
    assert len(out) == 2 and out[0].startswith("torch.Size([1,") and out[1].startswith("torch.Size([4,")
    assert (tmp_path / "example_store" / "store.json").exists()
