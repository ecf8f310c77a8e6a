"""Results from the committed store: tables (:mod:`.tables`), figures, measurements of imagined
data (:mod:`.metrics`), the paper's numbers beside ours, the results page and the generated
settings page (:mod:`.settings_page`, ``docs/settings.md``)."""
