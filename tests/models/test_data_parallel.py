"""interp.models.data_parallel: workers' gradients averaged over real gloo processes."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from interp.models.data_parallel import Team
from vla_steer.errors import VlaSteerError

sys.path.insert(0, str(Path(__file__).parent))
from team_check import batch  # noqa: E402


def read_rank(path: Path) -> dict:
    with safe_open(str(path), "pt") as f:
        return {**{key: f.get_tensor(key) for key in f.keys()}, "error": f.metadata()["error"]}


def test_two_workers_average_gradients_as_the_whole_batch_does(tmp_path) -> None:
    """Each worker backpropagates its half; after averaging, both hold the whole batch's gradient."""
    script = Path(__file__).parent / "team_check.py"
    subprocess.run([sys.executable, str(script), str(tmp_path)], check=True, timeout=120)
    ranks = [read_rank(tmp_path / f"rank{r}.safetensors") for r in range(2)]
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    x, y = batch()
    loss = ((model(x) - y) ** 2).mean()
    loss.backward()
    for seen in ranks:
        assert torch.equal(seen["start"], model.weight.detach())  # rank 1 took rank 0's weights
        torch.testing.assert_close(seen["weight_grad"], model.weight.grad)
        torch.testing.assert_close(seen["bias_grad"], model.bias.grad)
        torch.testing.assert_close(seen["loss"], loss.detach())  # equal halves: mean of means
        assert "diverged" in seen["error"]  # both ranks see rank 1's drift
    assert torch.equal(ranks[0]["weight_grad"], ranks[1]["weight_grad"])  # bit-equal: weights stay equal


def test_a_team_of_one_is_the_plain_run() -> None:
    solo, draws = Team.solo(), torch.Generator().manual_seed(7)
    assert torch.equal(torch.rand(5, generator=solo.generator(7)), torch.rand(5, generator=draws))
    assert solo.share(32, "batch size") == 32 and solo.leads
    layer = torch.nn.Linear(2, 1)
    layer(torch.ones(1, 2)).sum().backward()
    grad = layer.weight.grad.clone()
    solo.average_gradients(layer.parameters())
    assert torch.equal(layer.weight.grad, grad)


def test_workers_share_the_run_stream_and_keep_their_own_rows_of_each_draw() -> None:
    first, second = Team(0, 2), Team(1, 2)
    a, b = (torch.rand(8, generator=t.generator(3)) for t in (first, second))
    whole = torch.rand(8, generator=Team.solo().generator(3))
    assert torch.equal(a, whole) and torch.equal(b, whole)  # one process's draws, in every worker
    assert torch.equal(torch.cat([first.mine(whole), second.mine(whole)]), whole)
    assert first.mine(whole).shape == (4,) and not second.leads
    assert first.share(32, "batch size") == 16
    with pytest.raises(VlaSteerError, match="batch size 9 does not split into 2"):
        first.share(9, "batch size")
    with pytest.raises(VlaSteerError, match="batch of draws 7 does not split into 2"):
        second.mine(torch.zeros(7))
