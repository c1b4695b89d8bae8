# Sourced by the device scripts: installs the wheels in .whl/ that this machine lacks into /tmp/site
# (a carried scikit-learn must not shadow the machine's own) and puts /tmp/site on PYTHONPATH.
if [ -d .whl ]; then
  for wheel in .whl/*.whl; do
    module=$(basename "$wheel" | cut -d- -f1 | sed 's/scikit_learn/sklearn/; s/nuscenes_devkit/nuscenes/; s/pytest_xdist/xdist/')
    python -c "import $module" 2>/dev/null || python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$wheel"
  done
  export PYTHONPATH="/tmp/site:${PYTHONPATH:-}"
fi
