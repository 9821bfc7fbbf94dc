"""``volsurf card``: a dataset card in ``<domain>/card/`` so a user sees the data.

* ``index.html`` — the dataset browser (:mod:`pipeline.card.browser`): summary,
  a paged, filterable grid, one page per asset, QA marks saved as ``qa.json``.
* ``card.md`` — counts per stage and reason, ranges of the labels, QA marks
  when ``card/qa.json`` exists.
* ``histograms.png``, ``volume_area.png``, ``reasons.png`` — matplotlib
  figures (:mod:`pipeline.card.plots`), on the page too.
* ``confidence.png`` — point confidence of a strided subset of every sample's cloud, and in
  ``card.md`` a table of the samples per view count.
* ``contact_sheet.png`` — a few views of a few assets (one per family first).
* ``rejected.png`` — one picture per rejected or failed asset (the source
  mesh where the render stage never ran), labelled with its reason.

The package: ``summary`` (card.md, the contact sheet, what :func:`write_card` runs), ``browser`` and its
``browser_assets/`` (the page), ``plots`` (matplotlib figures), ``gallery`` (the rejected assets' pictures,
drawn with :mod:`stages.render.renderer` in a child process), ``qa`` (the QA marks file), ``swap`` (the
new card is written beside ``card/`` and swapped in as one unit: a kill leaves the old card or the new).
"""

from pipeline.card.summary import write_card

__all__ = ["write_card"]
