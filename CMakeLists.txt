cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(ColonTexture)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/colontexture/ColonTexture")
set(EXTENSION_CATEGORY "Surface Models")
set(EXTENSION_CONTRIBUTORS "The ColonTexture developers (ColonTexture)")
set(EXTENSION_DESCRIPTION "Seam-free texture coordinates for colon surface models from CT colonography or a colon segmentation, for colonoscopy simulators: centreline, Laplace surface-centreline correspondences, U/V texture coordinates and two-texture rotated-U shading, with glTF and OBJ export. Supported Slicer releases: 5.8, 5.10 and 5.12.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/colontexture/ColonTexture/main/ColonTexture/Resources/Icons/ColonTexture.png")
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/colontexture/ColonTexture/main/docs/slicer_3d_outside.png https://raw.githubusercontent.com/colontexture/ColonTexture/main/docs/slicer_3d_endoscopic.png")
set(EXTENSION_DEPENDS "NA") # Specified as a list or "NA" if no dependencies
set(EXTENSION_STATUS "Beta")
set(EXTENSION_LICENSE_FILE ${CMAKE_CURRENT_SOURCE_DIR}/LICENSE)
set(EXTENSION_README_FILE ${CMAKE_CURRENT_SOURCE_DIR}/README.md)

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules: the library (importable by the module) and the scripted module
add_subdirectory(ColonTextureLib)
add_subdirectory(ColonTexture)

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
