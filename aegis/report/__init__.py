"""`aegis report`: the reproduction report (tables beside the paper's, figures, a verdict per
claim, the compute used) from an MLflow store, or again from the CSVs it wrote.

    store --store.read_runs--> JobRun, JobRow --sources.build_sources--> Sources (CSV texts)
    Sources --data.parse--> ReportData --claims.judge / render.render_md / figures.draw--> md, PNG

The markdown and figures are made from the parsed CSVs on both paths, so `--from-csv` rebuilds
the same text. Only `store` talks to MLflow. A reader beside the applications: it may import
`aegis.tables`, `aegis.curves`, `aegis.tracking` and below, never the sweep or study package.
"""
