#-----------------------------------------------------------------------------
# The library, packaged with the extension as a sub-folder of the scripted modules
# (the DICOMLib pattern), so the ColonTexture module can "import ColonTextureLib".
set(MODULE_NAME ColonTextureLib)

# every module, sub-packages included (stages/, outputs/, evaluation/, synthetic/): the relative paths are kept
file(GLOB_RECURSE MODULE_PYTHON_SCRIPTS RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/*.py)
string(REGEX REPLACE "\\.py" "" MODULE_PYTHON_SCRIPTS "${MODULE_PYTHON_SCRIPTS}")

slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  WITH_SUBDIR
  )

#-----------------------------------------------------------------------------
# Shaders, textures and page templates beside the library (ColonTextureLib/Resources), in the build and install trees
set(_resources ${CMAKE_CURRENT_SOURCE_DIR}/../Resources)
file(COPY ${_resources}/Shaders ${_resources}/Textures ${_resources}/Templates
  DESTINATION ${CMAKE_BINARY_DIR}/${Slicer_QTSCRIPTEDMODULES_LIB_DIR}/${MODULE_NAME}/Resources)
install(DIRECTORY ${_resources}/Shaders ${_resources}/Textures ${_resources}/Templates
  DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/${MODULE_NAME}/Resources
  COMPONENT RuntimeLibraries)
