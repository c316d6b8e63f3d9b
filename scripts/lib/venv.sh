# Sourced by the bench scripts. `ensure_venv DIR PACKAGE...` creates the Python
# venv DIR on first use and installs from PyPI whichever of the packages it
# lacks (several scripts share a venv, each naming what it needs).
ensure_venv() {
    local dir=$1
    shift
    [[ -x "$dir/bin/python" ]] || python3 -m venv "$dir"
    local missing=() package
    for package in "$@"; do
        "$dir/bin/pip" show --quiet "$package" >/dev/null 2>&1 || missing+=("$package")
    done
    if ((${#missing[@]})); then
        "$dir/bin/pip" install --quiet --disable-pip-version-check "${missing[@]}"
    fi
}
