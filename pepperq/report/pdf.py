"""HTML to PDF: WeasyPrint (pure Python + Pango), falling back to headless Chromium's ``--print-to-pdf``.

WeasyPrint installs from PyPI but needs the Pango system library at import time; where it is absent
(or fails), Chromium (Debian package ``chromium``) prints the same HTML. With neither, no PDF is made
and the caller says so.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["CHROMIUM_FLAGS", "chromium_binary", "html_to_pdf", "current_umask"]

log = logging.getLogger(__name__)

#: Flags for headless Chromium in a container without network access (plus a fresh --user-data-dir).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def current_umask() -> int:
    """The process's umask, read without changing it (``os.umask`` alone would set it, racing other threads)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # no /proc (not Linux): the classic read-and-restore
    os.umask(mask)
    return mask


def chromium_binary() -> str | None:
    """Path of a Chromium/Chrome executable on PATH, or ``None``."""
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _weasyprint(html: str, base_dir: Path, target: Path) -> None:
    # WeasyPrint logs every parsing and layout step at INFO; keep the CLI's INFO output about the report.
    progress = logging.getLogger("weasyprint.progress")
    level = progress.level
    progress.setLevel(max(level, logging.WARNING))
    try:
        import weasyprint  # noqa: PLC0415 - optional; import fails without Pango

        weasyprint.HTML(string=html, base_url=str(base_dir)).write_pdf(str(target))
    finally:
        progress.setLevel(level)


def _chromium(html_path: Path, target: Path, timeout_s: float) -> None:
    binary = chromium_binary()
    if binary is None:
        raise RuntimeError("chromium is not installed")
    with tempfile.TemporaryDirectory(prefix="pepperq-chromium-") as profile:
        cmd = [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--no-pdf-header-footer",
               f"--print-to-pdf={target}", html_path.resolve().as_uri()]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    if proc.returncode != 0 or not target.is_file():
        raise RuntimeError(f"chromium exited {proc.returncode}: {proc.stderr.strip()[-500:]}")


def html_to_pdf(html: str, target: str | Path, engine: str = "auto", timeout_s: float = 120.0) -> str | None:
    """Write ``html`` as a PDF to ``target`` atomically.

    Args:
        html: a self-contained HTML document.
        target: output path.
        engine: ``"auto"`` (WeasyPrint, then Chromium), ``"weasyprint"``, ``"chromium"`` or ``"none"``.
        timeout_s: Chromium time limit, s.

    Returns:
        The engine that made the PDF, or ``None`` when none could (logged as a warning).

    Raises:
        ValueError: an unknown engine.
    """
    if engine not in ("auto", "weasyprint", "chromium", "none"):
        raise ValueError(f"pdf engine must be auto, weasyprint, chromium or none, got {engine!r}")
    if engine == "none":
        return None
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    engines = ["weasyprint", "chromium"] if engine == "auto" else [engine]
    errors = []
    for name in engines:
        fd, tmp = tempfile.mkstemp(suffix=".pdf.tmp", dir=target.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            if name == "weasyprint":
                _weasyprint(html, target.parent, tmp_path)
            else:
                fd, html_tmp = tempfile.mkstemp(suffix=".html", dir=target.parent)
                with os.fdopen(fd, "w", encoding="utf-8") as fh:
                    fh.write(html)
                try:
                    tmp_path.unlink()
                    _chromium(Path(html_tmp), tmp_path, timeout_s)
                finally:
                    Path(html_tmp).unlink(missing_ok=True)
            # mkstemp made it 0600: give the PDF a normal file's mode (0666 less the umask), like the HTML beside it.
            os.chmod(tmp_path, 0o666 & ~current_umask())
            os.replace(tmp_path, target)
            return name
        except Exception as exc:  # noqa: BLE001 - an optional engine may fail in many ways; try the next
            errors.append(f"{name}: {type(exc).__name__}: {exc}")
            tmp_path.unlink(missing_ok=True)
    log.warning("no PDF written to %s: %s", target, "; ".join(errors))
    return None
