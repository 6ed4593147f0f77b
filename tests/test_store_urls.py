"""Store URLs in messages: every secret masked, for URLs the parser takes and those it rejects;
a bare postgresql:// picks the installed driver or says which to install."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import given
from hypothesis import strategies as st

from tem_continual.cli import main
from tem_continual.errors import StoreError
from tem_continual.store import HeadStore, db
from tem_continual.store.urls import mask_secrets

SECRET = "Hunter2Secret"
URLS = [
    f"postgresql://u:{SECRET}@h:notaport/x",  # the parser rejects it
    f"postgresql://u:{SECRET}@127.0.0.1:1/x",  # parses; nothing listens there
    f"postgresql://u@127.0.0.1:1/x?password={SECRET}",
    f"postgresql+psycopg2://u:{SECRET}@127.0.0.1:1/x?sslpassword={SECRET}&application_name=t",
    f"nosuchdialect://u:{SECRET}@h/x",
    f"mysql://u:{SECRET}@h/x",  # no driver installed
    f"postgresql://u:{SECRET}@h/x?token={SECRET}&key={SECRET}",
    f"postgresql://u:p@{SECRET}@h/x",  # an unescaped @ inside the password
    f"://u:{SECRET}@",
]


@pytest.mark.parametrize("url", URLS)
def test_no_message_shows_a_secret(url: str, tmp_path: Path) -> None:
    with pytest.raises(StoreError) as err:
        HeadStore(url, tmp_path).list()
    assert SECRET not in str(err.value)
    for cmd in (["ls"], ["show", "a"], ["verify"], ["ls", "--json"]):
        r = CliRunner().invoke(main, [*cmd, "--store", url, "--blob-dir", str(tmp_path)])
        assert r.exit_code in (1, 2) and SECRET not in r.output, (cmd, r.output)
        assert r.exception is None or isinstance(r.exception, SystemExit)


def test_a_store_location_is_shown_masked(tmp_path: Path) -> None:
    url = db.parse_url(f"sqlite:///{tmp_path}/s.db?password={SECRET}")
    assert SECRET not in db.display(url)


_PASSWORD = st.text(
    alphabet=st.characters(blacklist_categories=["Cs", "Zs", "Cc"], blacklist_characters="@"),
    min_size=6,
    max_size=30,
).filter(lambda p: p.strip() == p)
_QUERY_VALUE = st.text(
    alphabet=st.characters(blacklist_categories=["Cs", "Zs", "Cc"], blacklist_characters="&;#'\" "),
    min_size=6,
    max_size=30,
)


@given(
    password=_PASSWORD,
    scheme=st.sampled_from(["postgresql", "postgresql+psycopg2", "mysql+pymysql", "x"]),
    port=st.sampled_from(["", ":5432", ":notaport"]),
    prefix=st.sampled_from(["", "error: ", "store "]),
)
def test_a_password_in_the_user_part_is_always_masked(password, scheme, port, prefix) -> None:
    text = f"{prefix}{scheme}://user:{password}@db-host{port}/tem trailing"
    masked = mask_secrets(text)
    # the text around the password is fixed: a password that is part of it (say "psycop" in
    # the scheme) may stay visible there; where the password was must be masked
    assert masked == f"{prefix}{scheme}://user:***@db-host{port}/tem trailing"


@given(
    value=_QUERY_VALUE,
    name=st.sampled_from(["password", "sslpassword", "PASSWORD", "token", "api_key", "secret"]),
)
def test_a_secret_query_parameter_is_always_masked(value, name) -> None:
    masked = mask_secrets(f"postgresql://u@h/x?application_name=a&{name}={value}&x=1")
    assert value not in masked and "application_name=a" in masked and masked.endswith("&x=1")


def test_a_bare_postgresql_url_gets_the_installed_driver(monkeypatch) -> None:
    url = db.parse_url("postgresql://u@h/x")
    if importlib.util.find_spec("psycopg2") is not None:
        assert url.drivername == "postgresql+psycopg2"
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name in ("psycopg", "psycopg2") else real(name, *a),
    )
    with pytest.raises(StoreError, match=r"pip install 'tem-continual\[postgres\]'") as err:
        db.parse_url(f"postgresql://u:{SECRET}@h/x")
    assert SECRET not in str(err.value)
    assert db.parse_url("postgresql+psycopg2://u@h/x").drivername == "postgresql+psycopg2"
