<PlusConfiguration version="2.1">
  <DataCollection StartupDelaySec="1.0">
    <DeviceSet Name="kneenav: stylus and femur reference (NDI Polaris)"
               Description="StylusTipToReference and ReferenceToTracker for kneenav serve --tracker" />
    <Device Id="TrackerDevice" Type="PolarisTracker" ToolReferenceFrame="Tracker">
      <DataSources>
        <DataSource Type="Tool" Id="Stylus" RomFile="NdiToolDefinitions/8700340.rom" />
        <DataSource Type="Tool" Id="Reference" RomFile="NdiToolDefinitions/8700449.rom" />
      </DataSources>
      <OutputChannels>
        <OutputChannel Id="TrackerStream">
          <DataSource Id="Stylus" />
          <DataSource Id="Reference" />
        </OutputChannel>
      </OutputChannels>
    </Device>
  </DataCollection>

  <CoordinateDefinitions>
    <!-- The stylus tip in the stylus marker's frame: paste YOUR pivot calibration here
         (fCal, or SlicerIGT's Pivot Calibration). Without it StylusTipToReference is the
         marker, not the tip, and every digitized point is off by the stylus length. -->
    <Transform From="StylusTip" To="Stylus"
      Matrix="1 0 0 0
              0 1 0 0
              0 0 1 0
              0 0 0 1" />
  </CoordinateDefinitions>

  <!-- 18945: kneenav serve keeps 18944, the port Slicer's OpenIGTLinkIF connects to -->
  <PlusOpenIGTLinkServer ListeningPort="18945" OutputChannelId="TrackerStream"
      SendValidTransformsOnly="TRUE" MaxNumberOfIgtlMessagesToSend="1"
      MaxTimeSpentWithProcessingMs="50">
    <DefaultClientInfo>
      <MessageTypes>
        <Message Type="TRANSFORM" />
      </MessageTypes>
      <TransformNames>
        <Transform Name="StylusTipToReference" />
        <Transform Name="ReferenceToTracker" />
      </TransformNames>
    </DefaultClientInfo>
  </PlusOpenIGTLinkServer>
</PlusConfiguration>
