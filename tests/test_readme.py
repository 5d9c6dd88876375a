"""The README's parameter table says what `jaxppg.guiding.parameters` does."""
from pathlib import Path

from jaxppg.guiding import parameters

README = Path(__file__).resolve().parent.parent / "README.md"


def _parameter_table():
    """{reference name: (options cell, paper cell, improved cell)} from the README."""
    lines = README.read_text().splitlines()
    start = lines.index("| parameter | options | `paper` | `improved` |") + 2
    rows = {}
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        name, options, paper, improved = (cell.strip() for cell in line.strip("|").split("|"))
        rows[name.strip("`")] = (options, paper, improved)
    return rows


def test_readme_lists_every_guiding_parameter_with_its_options_and_preset_values():
    rows = _parameter_table()
    assert set(rows) == set(parameters.REFERENCE_NAMES)
    for name, field in parameters.REFERENCE_NAMES.items():
        options, paper, improved = rows[name]
        if field in parameters.CHOICES:
            assert [o.strip() for o in options.split(",")] == list(parameters.CHOICES[field]), name
        for cell, preset in ((paper, "paper"), (improved, "improved")):
            assert parameters.resolve(preset, {name: cell}) == parameters.PRESETS[preset], (name, preset)
