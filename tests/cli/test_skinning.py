"""``fite skinning build`` and ``fite skinning check``."""

from tests.helpers import cli_error, cli_json, sphere_body


def test_cli_build_and_check(tmp_path, capsys):
    body_path = tmp_path / "toy_body.npz"
    sphere_body(subdivisions=1).save_npz(body_path)
    out = tmp_path / "f.npz"
    summary = cli_json(capsys, ["skinning", "build", "--body", str(body_path), "--res", "12",
                                "--out", str(out), "--quiet", "--json"])
    assert summary["resolution"] == 12
    result = cli_json(capsys, ["skinning", "check", str(out), "--json"])
    assert result["resolution"] == 12 and result["sum_err"] < 1e-5
    other = tmp_path / "other.npz"
    sphere_body(subdivisions=1, seed=9).save_npz(other)
    assert "another body" in cli_error(capsys, ["skinning", "check", str(out), "--body",
                                                str(other), "--json"])
