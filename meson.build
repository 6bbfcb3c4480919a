# Build of the rotorreg distribution (meson-python): three pure Python packages and one C extension,
# rotorreg._ckernel (the compiled core of the estimator; the numpy path runs where it is not built).
project(
  'rotorreg', 'c',
  version: run_command(['rotorreg/_kernel/version.py'], check: true).stdout().strip(),
  license: 'MIT',
  meson_version: '>=1.1',
  default_options: ['buildtype=release', 'b_ndebug=if-release', 'c_std=c99', 'warning_level=2'],
)

py = import('python').find_installation(pure: false)
cc = meson.get_compiler('c')

# numpy's C headers (a build requirement). Passed as -I: the .venv holding numpy may lie inside this tree.
numpy_include = run_command(py, ['-c', 'import numpy; print(numpy.get_include())'], check: true).stdout().strip()

# kernel.c (the estimator): -ffp-contract=off, no fused multiply-add, so it gives the numpy reference's bits
# on the same B. moments.c (the pass over the data): contraction allowed, built for the baseline and, on x86,
# also for AVX2+FMA (the extension picks that one at import where the processor has both).
# Threads (pthreads) share large problems and batches between the cores, without the GIL.
common_args = cc.get_supported_arguments(['-fno-math-errno', '-Werror=implicit-function-declaration',
                                          '-Wno-missing-field-initializers', '-Wno-unused-parameter'])
moments_args = common_args + cc.get_supported_arguments(['-ffp-contract=fast', '-fopenmp-simd'])
moments = [static_library('rotorreg_moments_base', 'rotorreg/_kernel/moments.c', pic: true,
                          c_args: moments_args + ['-DMOMENTS_VARIANT=base'])]
kernel_args = common_args + cc.get_supported_arguments(['-ffp-contract=off']) + ['-I' + numpy_include]
if host_machine.cpu_family() in ['x86_64', 'x86'] and cc.has_multi_arguments('-mavx2', '-mfma')
  moments += static_library('rotorreg_moments_avx2', 'rotorreg/_kernel/moments.c', pic: true,
                            c_args: moments_args + ['-DMOMENTS_VARIANT=avx2', '-mavx2', '-mfma'])
  kernel_args += ['-DHAVE_MOMENTS_AVX2']
endif

py.extension_module(
  '_ckernel',
  ['rotorreg/_kernel/kernel.c', 'rotorreg/_kernel/residuals.c', 'rotorreg/_kernel/stream.c',
   'rotorreg/_kernel/trust.c', 'rotorreg/_kernel/threads.c'],
  c_args: kernel_args,
  link_with: moments,
  dependencies: [py.dependency(), dependency('threads')],
  install: true,
  subdir: 'rotorreg',
)

# The import packages, under these names only (no generic top-level `cli` or `data_synth`).
pycache = ['__pycache__', 'io/__pycache__', 'batch/__pycache__']
install_subdir('rotorreg', install_dir: py.get_install_dir(), exclude_directories: pycache + ['_kernel'])
install_subdir('cli/rotorreg_cli', install_dir: py.get_install_dir(), exclude_directories: pycache)
install_subdir('data_synth/rotorreg_synth', install_dir: py.get_install_dir(), exclude_directories: pycache)
