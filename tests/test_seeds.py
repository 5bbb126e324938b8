"""The seed registry (data/seeds.toml, kipode.seeds)."""

import pytest

from kipode import seeds
from kipode.seeds import ROLES, SeedRegistryError, load_registry, seed_role


def test_shipped_registry_roles():
    reg = load_registry()
    assert seed_role(1) == "model-selection" and seed_role(7) == "model-selection"
    assert seed_role(13) == "test" and seed_role(21) == "test"
    assert seed_role(999_999) == "test"  # never used
    assert all(e["role"] in ROLES and e["served"] for e in reg.values())
    assert 13 in seeds.listed_test_seeds() and 1 not in seeds.listed_test_seeds()
    assert seeds.is_test_seed(3) and not seeds.is_test_seed(11)
    assert "run 8" in seeds.seed_served(11) and seeds.seed_served(424242) == ""


@pytest.mark.parametrize("seed", [-1, 1.0, True, "1"])
def test_bad_seed(seed):
    with pytest.raises(ValueError, match="seed"):
        seed_role(seed)


@pytest.mark.parametrize("text, match", [
    ("[seeds.1\nrole = 'test'", "not valid TOML"),
    ("[other]\nx = 1", "expected one table"),
    ("[seeds.x]\nrole = 'test'", "non-negative integer"),
    ("[seeds.4]\nrole = 'chosen'", "expected one of training, validation"),
    ("[seeds.4]\nserved = 'no role'", "role None"),
    ("[seeds.4]\nrole = 'test'\nnote = 'x'", "unknown fields"),
    ("[seeds]\n4 = 'test'", "expected a table"),
])
def test_malformed_registry(tmp_path, text, match):
    path = tmp_path / "seeds.toml"
    path.write_text(text)
    with pytest.raises(SeedRegistryError, match=match) as info:
        seed_role(4, path=path)
    assert str(path) in str(info.value)


def test_missing_registry(tmp_path, monkeypatch):
    monkeypatch.setenv("KIPODE_SEEDS", str(tmp_path / "none.toml"))
    with pytest.raises(SeedRegistryError, match="missing"):
        seed_role(1)


def test_own_registry(tmp_path):
    path = tmp_path / "seeds.toml"
    path.write_text('[seeds.4]\nrole = "tau-selection"\nserved = "my tau"\n')
    assert seed_role(4, path=path) == "tau-selection" and seed_role(1, path=path) == "test"
