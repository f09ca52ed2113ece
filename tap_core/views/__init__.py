"""What the workbench's pages show, computed: one module per page (`attention`, `perturbation`,
`labelling`, `scaling`), each holding the loops, group-bys, lookups and file reads that page
needs, without Streamlit. A page asks its widgets and calls these; the `tap` commands call the
same functions where they do the same thing."""
