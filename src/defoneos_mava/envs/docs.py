"""``python -m defoneos_mava.envs.docs``: regenerate docs/observations.md from the slot table."""

from pathlib import Path

from .observations import markdown_table

if __name__ == "__main__":
    out = Path("docs/observations.md")
    out.write_text(markdown_table())
    print(f"wrote {out}")
