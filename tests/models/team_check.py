"""Two data-parallel workers on a linear layer, run as a script by test_data_parallel.py (spawned
workers must import their function by name, which pytest's importlib mode does not allow for a test
module). Each worker writes what it saw to OUT/rank{r}.safetensors; the test computes the expected values."""

import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

from interp.models.data_parallel import Team, run_team
from vla_steer.errors import VlaSteerError

ROWS = 8


def batch() -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.linspace(-1.0, 1.0, ROWS * 3).reshape(ROWS, 3)
    return x, torch.stack([x.sum(1), x[:, 0] * x[:, 2]], dim=1)


def worker(team: Team, out: Path) -> None:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    if team.rank:
        with torch.no_grad():
            model.weight.add_(1.0)  # built differently: start_in_sync must give rank 0's
    team.start_in_sync(model)
    start = model.weight.detach().clone()
    x, y = batch()
    part = slice(team.rank * ROWS // team.size, (team.rank + 1) * ROWS // team.size)
    loss = ((model(x[part]) - y[part]) ** 2).mean()
    loss.backward()
    team.average_gradients(model.parameters())
    mean_loss = team.mean(loss.detach())
    team.check_in_sync(model)  # equal: passes
    if team.rank:
        with torch.no_grad():
            model.bias.add_(1e-6)
    try:
        team.check_in_sync(model)
        error = None
    except VlaSteerError as exc:
        error = str(exc)
    save_file(
        {"start": start, "weight_grad": model.weight.grad, "bias_grad": model.bias.grad, "loss": mean_loss},
        str(out / f"rank{team.rank}.safetensors"),
        metadata={"error": error or ""},
    )


if __name__ == "__main__":
    run_team(worker, 2, Path(sys.argv[1]))
