"""HTML reports of the dataset tools: ``monaco4d stats --report`` (:mod:`.stats_html`) and
``monaco4d validate --deep --report`` (:mod:`.deep_html`), on the shared page and atomic-directory
helpers of :mod:`.page`. Each report is one folder: ``index.html`` (inline CSS, an optional few lines
of JavaScript to sort tables) and the PNGs it links to by relative path.
"""
