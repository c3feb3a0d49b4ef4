"""``surfacenet view``: write a material's preview page (one HTML file that works offline).

Exit codes: 0 written (and, with ``--serve``, served until Ctrl-C); 1 an error (one line on
stderr naming the file, nothing written); 2 usage error.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("target", type=click.Path(path_type=Path), metavar="CAPTURE")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Page to write [default: NAME.view.html beside the maps].")
@click.option("--input", "photo", type=click.Path(dir_okay=False, path_type=Path),
              help="The photo of a single capture [default: the one its maps name, beside them].")
@click.option("--open", "open_browser", is_flag=True, help="Open the page in the default browser.")
@click.option("--serve", is_flag=True,
              help="Serve the page's folder on 127.0.0.1 (a free port), print the URL; Ctrl-C stops.")
def view(target: Path, output: Path | None, photo: Path | None, open_browser: bool, serve: bool) -> None:
    """Write NAME.view.html: the material on a plane and a sphere under a flashlight that follows
    the pointer, its maps, and its photo(s) beside renders from their camera and flash.

    CAPTURE is a capture's stem (out/photo for out/photo_basecolor.png ...), its .gltf, a
    capture-set's NAME.fit.json, or a folder with one capture. The maps must be metal/rough
    (capture --workflow metal-rough). The page inlines three.js, the maps and the photos: it
    works opened from disk, offline.

    \b
    Example:
      surfacenet capture photo.jpg -o out --workflow metal-rough --material gltf
      surfacenet view out/photo --open
    """
    from ..errors import SurfaceNetError
    from ..view import find_three_bundle, resolve_material, write_page

    try:
        bundle = find_three_bundle()
        material = resolve_material(target, photo=photo)
        page = write_page(material, output, bundle=bundle)
    except SurfaceNetError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    for warning in material.warnings:
        click.echo(f"warning: {warning}", err=True)
    click.echo(f"wrote {page}", err=True)
    if serve:
        _serve(page, open_browser)
    elif open_browser:
        import webbrowser

        webbrowser.open(page.resolve().as_uri())


def _serve(page: Path, open_browser: bool) -> None:
    """Serve ``page``'s folder on 127.0.0.1 until Ctrl-C (or SIGTERM)."""
    import functools
    import http.server
    import signal
    from urllib.parse import quote

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
            pass  # one line per request would bury the URL

    handler = functools.partial(Handler, directory=str(page.resolve().parent))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    except OSError as exc:
        click.echo(f"error: cannot serve on 127.0.0.1 ({exc.strerror or exc})", err=True)
        sys.exit(1)
    url = f"http://127.0.0.1:{server.server_address[1]}/{quote(page.name)}"

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    click.echo(url)
    click.echo("serving; Ctrl-C stops", err=True)
    sys.stdout.flush()
    if open_browser:
        import webbrowser

        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    click.echo("stopped", err=True)
