"""Tune a scene in the browser: ``cumuliform preview [PRESET_OR_FILE]`` (docs/preview.md).

The package, by job:

* ``session``: ``PreviewSession``, the scene on the page: changes read again by the scene loader, every stage of
  the preview (density map ... tone map) kept until one of its inputs changes, saving as a scene file;
* ``controls``: ``CONTROLS``, the scene keys the page shows (one ``Control("table", "key")`` each; the widget,
  range and words come from the key's declaration);
* ``jobs``: ``RenderJob``, ``cumuliform run`` of the scene on screen in a child process, and its progress;
* ``server``: the Starlette app over a session (``create_app``), ``bind`` and ``serve``;
* ``static/``: the page (plain HTML, CSS and JS, no build step);
* ``benchmark``: the page's latency in headless Chromium, ``python -m cumuliform.preview.benchmark fig7a``.

In Python::

    session = PreviewSession.open("fig7a", workdir)
    state = session.apply([("render", "sun_elevation_deg", 20.0)])   # {"error": None, "rebuilt": {...}, ...}
    png, rebuilt = session.frame(500)                                  # {"render": 0.2, "tone map": 0.01}
    session.save("fig7a-tuned.toml")
"""
