# conda env create -f environment.yml && conda activate deeprig-lite
# The same dependencies as pyproject.toml (tests/test_packaging.py checks it).
name: deeprig-lite
channels:
  - conda-forge
dependencies:
  - python>=3.10
  - pip
  - pip:
      - torch>=2.1
      - numpy>=1.24
      - matplotlib>=3.7
      - ipywidgets>=8.0
      - scikit-image>=0.21
      - imageio>=2.31
      - imageio-ffmpeg>=0.4.9
      - tqdm>=4.65
      - pytest>=7.4
      - pytest-xdist>=3.3
      - nbmake>=1.4
      - jupytext>=1.15
      - hypothesis>=6.80
      - ruff>=0.1
      - nbclient>=0.8
      - ipykernel>=6.0
      - pygltflib>=1.16
      - playwright>=1.40  # drives Debian's chromium (apt-get install chromium) for tests/test_export.py and tests/test_browser.py
      - voila>=0.5  # serves the posing notebook to that browser (tests/test_browser.py)
      - pybullet>=3.2  # the mocap extra: DeepMimic's motion-capture clips
      - -e .[dev]
