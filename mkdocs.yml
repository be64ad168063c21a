# The docs site: the narrative pages of docs/ and an API reference generated from the docstrings
# (mkdocstrings). `make docs` builds it with every warning an error, as CI does.
site_name: sim3fit
site_description: Maximum-likelihood 3-D similarity from points with anisotropic, inhomogeneous covariances
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
nav:
  - Home: index.md
  - The command line: cli.md
  - Point files (sim3fit.io): io.md
  - Architecture: architecture.md
  - Guide:
      - Conventions: conventions.md
      - The contract (messages, exit codes): contract.md
      - Geodesy (Helmert, PROJ, ENU): geodesy.md
      - Helmert parameters: helmert.md
      - SINEX and correlated covariances: sinex.md
      - Trajectories: trajectory.md
      - Outliers and the robust fit: outliers.md
      - Batches on Dask: dask.md
  - The paper:
      - Errata: errata.md
      - Method 2 (FNS): method2.md
      - Fig. 2 and the KCR bound: fig2.md
      - The GPS experiment (Table 2): gps.md
  - API reference:
      - sim3fit: api/sim3fit.md
      - sim3fit.trajectory: api/trajectory.md
      - sim3fit.geodesy.helmert: api/helmert.md
      - sim3fit.geodesy: api/geodesy.md
      - sim3fit.geodesy.sinex: api/sinex.md
      - sim3fit.geodesy.ssc: api/ssc.md
      - sim3fit.geodesy.epochs: api/epochs.md
      - sim3fit.geodesy.rates: api/rates.md
      - sim3fit.io: api/io.md
      - sim3fit.diagnostics: api/diagnostics.md
      - sim3fit.dask: api/dask.md
      - sim3fit.stereo: api/stereo.md
      - sim3fit.problems: api/problems.md
