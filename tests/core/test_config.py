import json

import pytest

from stereopatch.config import PRESETS, PolicyConfig, from_dict, get_preset, to_dict


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name):
    cfg = get_preset(name)
    again = from_dict(PolicyConfig, json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg


def test_paper_preset_is_the_papers_geometry():
    p = get_preset("paper").perception
    assert p.grid == (20, 40) and p.image_size == (320, 640)
    assert (p.rgb.kind, p.rgb.patch) == ("dinov3", 16) and (p.depth.kind, p.depth.patch) == ("defm", 14)
    # each branch's input size yields the same lattice: 640x320 / 16 and 560x280 / 14
    assert (640 // 16, 320 // 16) == (560 // 14, 280 // 14) == (p.grid[1], p.grid[0])


def test_bad_configs_are_named():
    with pytest.raises(KeyError, match="known presets"):
        get_preset("nope")
    d = to_dict(get_preset("compact"))
    d["perception"]["bogus"] = 1
    with pytest.raises(ValueError, match="bogus"):
        from_dict(PolicyConfig, d)
    d = to_dict(get_preset("compact"))
    d["perception"]["variant"] = "magic"
    with pytest.raises(ValueError, match="magic"):
        from_dict(PolicyConfig, d)
