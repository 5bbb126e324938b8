# conda env create -f environment.yml && conda activate kipode && pip install -e .
# One list of packages: requirements.txt. torch comes first, the CPU build.
name: kipode
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - -r requirements.txt
