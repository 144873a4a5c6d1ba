"""PackedRows: every field of every row comes back bit for bit, whatever the module dtype."""

from __future__ import annotations

import pytest
import torch

from torchrl_fl.transforms._rows import PackedRows


def test_fields_round_trip_through_one_gather():
    gen = torch.Generator().manual_seed(0)
    n = 7
    fields = {
        "flag": torch.rand(n, 1, generator=gen) < 0.5,  # declared first, laid out last
        "state": torch.randint(-(2**62), 2**62, (n,), generator=gen),
        "tally": torch.randn(n, 2, 5, generator=gen),
        "mask": torch.rand(n, 5, generator=gen) < 0.5,
        "penalty": torch.tensor([[-1000.0], [float("inf")], [0.5], [0.0], [-0.0], [3.0], [1e-30]]),
    }
    rows = PackedRows(**fields)
    assert rows.table.dtype == torch.int64 and rows.table.shape[0] == n
    index = torch.tensor([[6, 0, 3], [3, 3, 1]])
    got = rows.unpack(rows.gather(index))
    for (name, want), value in zip(fields.items(), got, strict=True):
        assert value.shape == index.shape + want.shape[1:], name
        assert value.dtype == want.dtype, name
        assert torch.equal(value.contiguous().reshape(-1).view(torch.uint8),
                           want[index.reshape(-1)].reshape(-1).view(torch.uint8)), name
    scalar = rows.unpack(rows.gather(torch.tensor(2)))
    assert scalar[1].shape == () and scalar[1].item() == fields["state"][2].item()


def test_bad_fields_are_refused():
    with pytest.raises(ValueError, match="first dim"):
        PackedRows(a=torch.zeros(2), b=torch.zeros(3))
    with pytest.raises(ValueError, match="float64"):
        PackedRows(a=torch.zeros(2, dtype=torch.float64))
