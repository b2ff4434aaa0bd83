"""The EMA helper: its decay schedule and update against the definition, the shadow kept out of the
owner's state, placement following the live module, state round trips and the policy's use of it."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from stereopatch.core.ema import EMA


def _net():
    torch.manual_seed(0)
    n = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))
    n[0].weight.requires_grad_(False)  # a frozen weight is neither averaged nor saved
    return n


def test_schedule_and_update_follow_the_definition():
    live = _net()
    ema = EMA(live, max_decay=0.9)
    assert ema.decay() == 0.0  # 1 - 1^-0.75
    with torch.no_grad():
        live[1].weight.add_(1.0)
    assert ema.update(live) == 0.0 and ema.step == 1  # a plain copy
    torch.testing.assert_close(ema.shadow(live)[1].weight, live[1].weight)
    expected_decay = min(0.9, 1 - 2 ** -0.75)
    assert ema.decay() == pytest.approx(expected_decay)
    before = ema.shadow(live)[1].weight.clone()
    with torch.no_grad():
        live[1].weight.mul_(3.0)
    d = ema.update(live)
    torch.testing.assert_close(ema.shadow(live)[1].weight, d * before + (1 - d) * live[1].weight)
    for _ in range(50):
        ema.update(live)
    assert ema.decay() == 0.9  # capped


def test_frozen_parameters_and_shared_modules():
    live = _net()
    shared = live[0]
    ema = EMA(live, max_decay=0.5, share=[shared])
    assert ema.shadow(live)[0] is shared  # not copied
    assert set(ema.state_dict(live)) == {"1.weight", "1.bias", "0.bias"}
    assert shared.bias.requires_grad  # the shared module is left as it was
    assert not any(p.requires_grad for p in ema.shadow(live)[1].parameters())  # the copy is frozen


def test_state_round_trip_missing_name_and_reset():
    live = _net()
    a = EMA(live, max_decay=0.5)
    with torch.no_grad():
        live[1].bias.fill_(2.0)
    a.update(live)
    a.update(live)
    sd = {k: v.clone() for k, v in a.state_dict(live).items()}
    b = EMA(live, max_decay=0.5)
    b.load_state_dict(live, sd, step=a.step)
    assert b.step == 2
    for k, v in b.state_dict(live).items():
        torch.testing.assert_close(v, sd[k])
    with pytest.raises(KeyError, match="EMA weights lack '1.bias'"):
        b.load_state_dict(live, {k: v for k, v in sd.items() if k != "1.bias"})
    with torch.no_grad():
        live[1].bias.fill_(-1.0)
    b.load_state_dict(live, None)  # reset to the live weights
    torch.testing.assert_close(b.shadow(live)[1].bias, live[1].bias)


def test_shadow_follows_the_live_dtype():
    live = _net()
    ema = EMA(live, max_decay=0.5, share=[live[0]])  # the first parameters are shared ones
    live.double()
    assert ema.shadow(live)[1].weight.dtype == torch.float64
    ema.update(live)  # works after the move
    assert ema.shadow(live)(torch.zeros(1, 3, dtype=torch.float64)).dtype == torch.float64


def test_bad_decay_is_refused():
    with pytest.raises(ValueError, match="max_decay must be in"):
        EMA(_net(), max_decay=1.5)


def test_policy_keeps_the_shadow_out_of_its_state_dict():
    from stereopatch.core.config import get_preset
    from stereopatch.model.policy import Policy

    p = Policy(get_preset("compact", head="dp"))
    n_state = len(p.state_dict())
    assert p.has_ema and p.ema_step == 0
    assert all(not k.startswith("_ema") for k in p.state_dict())
    p.ema_update()
    assert p.ema_step == 1 and len(p.state_dict()) == n_state
    assert set(p.ema_state_dict()) == {n for n, q in p._live().named_parameters() if q.requires_grad}
