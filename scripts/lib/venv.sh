# Sourced by the bench scripts. `ensure_venv DIR PACKAGE...` creates the Python
# venv DIR with the packages from PyPI on first use; an existing venv is kept.
ensure_venv() {
    local dir=$1
    shift
    if [[ ! -x "$dir/bin/python" ]]; then
        python3 -m venv "$dir"
        "$dir/bin/pip" install --quiet --disable-pip-version-check "$@"
    fi
}
