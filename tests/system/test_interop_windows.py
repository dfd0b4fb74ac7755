"""The Windows DLLs cross-compiled with mingw-w64: present in the FMUs and exporting the API.

They cannot be run here (no Windows); the checks are static: PE32+ x86-64 DLL, every required
FMI function in the export table (read with a small PE parser, cross-checked with objdump when
present), and only system DLLs imported (no MinGW runtime DLL that a user would lack).
Without the cross compiler the tests skip, except under CI (env CI), which installs it.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import zipfile

import pytest

from fmu_src import build_windows
from fmu_src.build import FMI_HEADERS, build_fmu
from fmu_src.variables import ALL_MODELS, FMI_VERSIONS

#: DLLs every 64-bit Windows has; the FMU may import nothing else.
SYSTEM_DLLS = {"kernel32.dll", "msvcrt.dll"}
IMAGE_FILE_MACHINE_AMD64 = 0x8664
PE32_PLUS = 0x20B


def _require_cross_compiler() -> None:
    if build_windows.cross_compiler() is None:
        if os.environ.get("CI", "").lower() not in ("", "0", "false", "no"):
            pytest.fail(f"CI installs gcc-mingw-w64-x86-64 but {build_windows.CROSS_CC} is missing")
        pytest.skip(f"{build_windows.CROSS_CC} not installed (apt-get install gcc-mingw-w64-x86-64)")


def required_functions(fmi_version: str) -> set[str]:
    """Functions a co-simulation FMU must export, read from the headers FMPy ships.

    FMI 2: everything except the Model Exchange section. FMI 3 (since 3.0.1): everything.
    """
    if fmi_version == "2.0":
        text = (FMI_HEADERS / "fmi2Functions.h").read_text()
        # The section banners appear twice (macros, then declarations): cut at the last ones.
        me_start = text.rindex("Functions for FMI2 for Model Exchange")
        cs_start = text.rindex("Functions for FMI2 for Co-Simulation")
        text = text[:me_start] + text[cs_start:]
        return set(re.findall(r"FMI2_Export\s+fmi2\w+TYPE\s+(fmi2\w+)\s*;", text))
    text = (FMI_HEADERS / "fmi3Functions.h").read_text()
    return set(re.findall(r"FMI3_Export\s+fmi3\w+TYPE\s+(fmi3\w+)\s*;", text))


# ---------------------------------------------------------------- a minimal PE reader

def _cstr(data: bytes, offset: int) -> str:
    return data[offset:data.index(b"\0", offset)].decode("ascii")


def pe_info(data: bytes) -> dict:
    """Machine, optional-header magic, exported names and imported DLLs of a PE image."""
    pe = struct.unpack_from("<I", data, 0x3C)[0]
    assert data[pe:pe + 4] == b"PE\0\0", "not a PE image"
    machine, n_sections = struct.unpack_from("<HH", data, pe + 4)
    opt_size = struct.unpack_from("<H", data, pe + 20)[0]
    opt = pe + 24
    magic = struct.unpack_from("<H", data, opt)[0]
    dirs = opt + (112 if magic == PE32_PLUS else 96)  # data directories follow the fixed part
    sections = [struct.unpack_from("<8sIIII", data, opt + opt_size + 40 * i) for i in range(n_sections)]

    def at(rva: int) -> int:  # file offset of a relative virtual address
        for _, vsize, vaddr, raw_size, raw_ptr in sections:
            if vaddr <= rva < vaddr + max(vsize, raw_size):
                return raw_ptr + rva - vaddr
        raise ValueError(f"RVA {rva:#x} in no section")

    exp_rva, imp_rva = struct.unpack_from("<I", data, dirs)[0], struct.unpack_from("<I", data, dirs + 8)[0]
    exports = []
    if exp_rva:
        n_names, names_rva = struct.unpack_from("<I", data, at(exp_rva) + 24)[0], \
            struct.unpack_from("<I", data, at(exp_rva) + 32)[0]
        exports = [_cstr(data, at(struct.unpack_from("<I", data, at(names_rva) + 4 * i)[0]))
                   for i in range(n_names)]
    imports, desc = [], at(imp_rva) if imp_rva else None
    while desc is not None and any(data[desc:desc + 20]):
        imports.append(_cstr(data, at(struct.unpack_from("<I", data, desc + 12)[0])))
        desc += 20
    return {"machine": machine, "magic": magic, "exports": set(exports), "imports": imports}


# ---------------------------------------------------------------- the tests

@pytest.fixture(scope="module")
def dlls(tmp_path_factory) -> dict[tuple[str, str], bytes]:
    """Each FMU built and given its Windows binary; the DLL bytes read back from the archive."""
    _require_cross_compiler()
    out = tmp_path_factory.mktemp("win")
    found = {}
    for model in ALL_MODELS:   # the plants and the controller
        for version in FMI_VERSIONS:
            fmu = build_fmu(model, version, out)
            assert build_windows.add_windows_binaries(fmu, model, version)
            with zipfile.ZipFile(fmu) as zf:
                found[model, version] = zf.read(build_windows.dll_member(model, version))
                assert zf.testzip() is None
                found[model, version, "names"] = zf.namelist()
    return found


CASES = [(m, v) for m in ALL_MODELS for v in FMI_VERSIONS]


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_fmu_keeps_linux_binary_and_gains_dll(dlls, model, fmi_version) -> None:
    names = dlls[model, fmi_version, "names"]
    linux = {"2.0": "linux64", "3.0": "x86_64-linux"}[fmi_version]
    windows = {"2.0": "win64", "3.0": "x86_64-windows"}[fmi_version]
    assert f"binaries/{linux}/{model}.so" in names
    assert f"binaries/{windows}/{model}.dll" in names
    assert "modelDescription.xml" in names


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_dll_is_x86_64_and_exports_every_required_function(dlls, model, fmi_version) -> None:
    info = pe_info(dlls[model, fmi_version])
    assert (info["machine"], info["magic"]) == (IMAGE_FILE_MACHINE_AMD64, PE32_PLUS)
    missing = required_functions(fmi_version) - info["exports"]
    assert not missing, f"{model} FMI {fmi_version} DLL lacks {sorted(missing)}"


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_dll_imports_only_system_dlls(dlls, model, fmi_version) -> None:
    imports = {name.lower() for name in pe_info(dlls[model, fmi_version])["imports"]}
    assert imports and imports <= SYSTEM_DLLS, imports


def test_required_function_lists_are_complete() -> None:
    # Guards the header parsing itself: wrong regexes would make the export test vacuous.
    fmi2, fmi3 = required_functions("2.0"), required_functions("3.0")
    assert {"fmi2DoStep", "fmi2Instantiate", "fmi2GetReal", "fmi2SerializeFMUstate"} <= fmi2
    assert "fmi2GetDerivatives" not in fmi2 and len(fmi2) == 34
    assert {"fmi3DoStep", "fmi3GetFloat64", "fmi3UpdateDiscreteStates", "fmi3GetClock"} <= fmi3
    assert len(fmi3) == 75


@pytest.mark.skipif(shutil.which("objdump") is None, reason="binutils objdump not installed")
def test_pe_reader_agrees_with_objdump(dlls, tmp_path) -> None:
    dll = tmp_path / "x.dll"
    dll.write_bytes(dlls["ConstrainedRobot", "3.0"])
    text = subprocess.run(["objdump", "-p", str(dll)], capture_output=True, text=True, check=True).stdout
    table = text.split("[Ordinal/Name Pointer] Table", 1)[1].split("\n\n", 1)[0]
    listed = set(re.findall(r"\]\s+(\w+)", table))
    assert listed == pe_info(dll.read_bytes())["exports"]
